"""The pages' shared frame: one stylesheet (large type, readable at 1366x768 and on a tablet),
the navigation, and the small script that sends changes with the CSRF token."""

from __future__ import annotations

import html
from datetime import datetime
from typing import Any

from fastapi import HTTPException, Request
from fastapi.responses import HTMLResponse

from gazetable.web.storeview import StoreView, StoreViewError

CSS = """
*{box-sizing:border-box}body{font-family:system-ui,sans-serif;font-size:17px;line-height:1.4;color:#111;
margin:0;background:#fafafa}main{max-width:70em;margin:0 auto;padding:.5em 1em 3em}
nav{background:#0072B2;padding:.5em 1em}nav a{color:#fff;margin-right:1.4em;text-decoration:none;font-weight:600}
h1{font-size:1.6em;margin:.6em 0 .3em}h2{font-size:1.25em;margin:1.2em 0 .4em}
table{border-collapse:collapse;margin:.4em 0;background:#fff}td,th{border:1px solid #ccc;padding:.3em .6em;
text-align:left;vertical-align:top}th{background:#eee}.num{text-align:right}.scroll{overflow-x:auto}
.note{color:#555}.err{color:#B00}.ok{color:#006B4E}button,select,input,textarea{font-size:1em;padding:.35em .6em}
button{cursor:pointer;border:1px solid #555;border-radius:.3em;background:#fff}
.plots{display:flex;flex-wrap:wrap;gap:1em}.plots figure{margin:0;background:#fff;border:1px solid #ddd;padding:.3em}
figcaption{font-weight:600}.pill{display:inline-block;padding:.05em .5em;border-radius:.8em;font-size:.85em}
iframe.summary{width:100%;height:80vh;border:1px solid #ccc;background:#fff}
@media (max-width:800px){body{font-size:16px}td,th{padding:.25em .35em}}
"""

SCRIPT = """
function gzCsrf(){const m=document.cookie.match(/(?:^|; )gt_csrf=([^;]*)/);return m?decodeURIComponent(m[1]):""}
async function gzSend(method,url,body){
 const r=await fetch(url,{method,headers:{"content-type":"application/json","x-csrf-token":gzCsrf()},
   body:body===undefined?undefined:JSON.stringify(body)});
 let j={};try{j=await r.json()}catch(e){}
 if(!r.ok)throw new Error(j.detail||(r.status+" "+r.statusText));return j}
function gzSay(id,text,ok){const e=document.getElementById(id);if(e){e.textContent=text;e.className=ok?"ok":"err"}}
"""

NAV = (('/dashboard/', "Dashboard"), ("/ui/live", "At the table"), ("/ui/children", "Children"))


def esc(value: Any) -> str:
    return html.escape("" if value is None else str(value))


def when(iso: str | None) -> str:
    """A stored ISO-8601 time as 'YYYY-MM-DD HH:MM' (escaped; '-' when missing)."""
    if not iso:
        return "-"
    try:
        return esc(datetime.fromisoformat(str(iso)).strftime("%Y-%m-%d %H:%M"))
    except ValueError:
        return esc(iso)


def page(title: str, body: str, *, user: str | None = None, script: str = "", nav: bool = True) -> HTMLResponse:
    """A whole page: head, navigation (with who is logged in), ``body`` and its script."""
    links = "".join(f'<a href="{href}">{esc(name)}</a>' for href, name in NAV)
    who = f'<span style="color:#fff;float:right">{esc(user)}</span>' if user else ""
    head = f"<nav>{links}{who}</nav>" if nav else ""
    return HTMLResponse(
        f'<!doctype html><html lang="en"><head><meta charset="utf-8">'
        f'<meta name="viewport" content="width=device-width,initial-scale=1"><title>{esc(title)} - gazetable</title>'
        f"<style>{CSS}</style></head><body>{head}<main>{body}</main>"
        f"<script>{SCRIPT}{script}</script></body></html>")


def view(request: Request) -> StoreView:
    return request.app.state.view


def user_of(request: Request) -> str:
    return str(request.scope.get("state", {}).get("user") or "")


def call(fn: Any, *args: Any, **kwargs: Any) -> Any:
    """A StoreView call whose 'not found' / 'conflict' becomes the HTTP answer with its message."""
    try:
        return fn(*args, **kwargs)
    except StoreViewError as exc:
        raise HTTPException(status_code=exc.status, detail=str(exc)) from None


def table(headers: list[str], rows: list[list[str]], *, attrs: str = "", numeric: set[int] | None = None) -> str:
    """An HTML table of already-escaped cells; ``numeric`` column indexes align right."""
    numeric = numeric or set()
    head = "".join(f"<th>{h}</th>" for h in headers)
    body = "".join("<tr>" + "".join(f'<td class="num">{c}</td>' if i in numeric else f"<td>{c}</td>"
                                    for i, c in enumerate(r)) + "</tr>" for r in rows)
    return f'<div class="scroll"><table {attrs}><tr>{head}</tr>{body}</table></div>'
