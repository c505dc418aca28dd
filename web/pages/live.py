"""``/ui/live``: the live panel at the table (also framed at the top of the 3D dashboard).

A large "now looking at" in the target's colour (eye contact called out), the last 60 s as
coloured bands, this session's counters, alerts (a camera or depth unit down, the face not seen
for over 3 s), the calibration in use, and one-click corrections ("wrong", or "was looking at"
a target; keys W and 1-9). The page re-reads its panel (server-rendered HTML) twice a second.
"""

from __future__ import annotations

import json
import logging
from typing import Any

from fastapi import APIRouter, HTTPException, Request
from fastapi.responses import HTMLResponse
from pydantic import BaseModel, ConfigDict, Field

from gazetable.web.indices import fmt
from gazetable.web.pages.api import store_correction
from gazetable.web.pages.layout import esc, page, user_of, view
from gazetable.web.palette import text_colour

logger = logging.getLogger(__name__)

router = APIRouter(prefix="/ui", include_in_schema=False)

POLL_MS = 500

LIVE_CSS = """#gz-now{border-radius:.4em;padding:.4em .7em;margin:.3em 0}.now-small{font-size:.9em}
.now-big{font-size:clamp(1.8em,6vw,2.6em);font-weight:700;line-height:1.15}
.eye{display:inline-block;margin-top:.2em;padding:.1em .6em;border:3px solid currentColor;border-radius:.4em;
font-weight:800;letter-spacing:.05em}
.alert{background:#000;color:#F0E442;font-weight:700;padding:.35em .6em;border-radius:.3em;margin:.25em 0}
.alert::before{content:"\u26a0  "}
#gz-strip{position:relative;height:2.2em;background:#eee;border:1px solid #999}
#gz-strip .band{position:absolute;top:0;bottom:0}.axis{display:flex;justify-content:space-between;font-size:.8em}
#gz-counters td{padding:.2em .5em}.correct button{margin:.15em;min-height:2.4em}
.meta{font-size:.85em;color:#333;margin-top:.4em}"""

SCRIPT = """const root=document.getElementById("gz-root");let busy=false;
async function refresh(){if(busy)return;busy=true;try{const r=await fetch("/ui/live/panel",{cache:"no-store"});
 if(r.ok)root.innerHTML=await r.text();else root.innerHTML='<p class="err">'+(r.status===401?"Logged out: log in again.":"Panel unavailable ("+r.status+")")+"</p>"}
 catch(e){}finally{busy=false}}
async function correct(kind,target){try{const c=await gzSend("POST","/ui/live/corrections",{kind,target});
 gzSay("gz-msg","Stored: "+(kind==="wrong"?"wrong":"was "+(c.target_label||c.target))+" at "+c.t_s.toFixed(1)+" s",true);refresh()}
 catch(err){gzSay("gz-msg",err.message,false)}}
root.addEventListener("click",e=>{const b=e.target.closest("[data-correct]");if(!b)return;
 correct(b.dataset.correct,b.dataset.target||null)});
document.addEventListener("keydown",e=>{if(e.target.closest&&e.target.closest("input,textarea,select"))return;
 if(e.key==="w"||e.key==="W"){correct("wrong",null)}else if(/^[1-9]$/.test(e.key)){
 const b=root.querySelectorAll("[data-correct=was]")[parseInt(e.key)-1];if(b)correct("was",b.dataset.target)}});
setInterval(refresh,%d);"""


class LiveCorrection(BaseModel):
    model_config = ConfigDict(extra="forbid")
    kind: str = Field(pattern="^(wrong|was)$")
    target: str | None = Field(default=None, max_length=64)


def _state(request: Request) -> dict[str, Any]:
    return request.app.state.state_provider()


def _calibration(request: Request, child_code: str | None) -> str:
    rig = request.app.state.rig
    text = view(request).store.get_child_param(child_code, "gaze_model") if child_code else None
    child = "no child"
    if child_code:
        try:
            child = f"gaze model of {json.loads(text).get('date') or '?'}" if text else "population gaze model"
        except (json.JSONDecodeError, AttributeError):
            child = "gaze model unreadable"
    return f"Calibration: rig {esc(rig.name or '-')} of {esc(rig.date or '-')}; {esc(child)}."


def _counters(c: dict[str, Any], labels: dict[str, str], corrections: int) -> str:
    looks = ", ".join(f"{esc(labels.get(t, t))} {n}" for t, n in sorted(c["looks"].items(), key=lambda kv: -kv[1]))
    rows = [("eye_contact", "Eye contact", f'{c["eye_contact_bouts"]} bouts, {c["eye_contact_s"]:.1f} s'),
            ("joint_attention", "Joint attention",
             f'{c["ja_success"]} followed, {c["ja_failure"]} missed, mean {fmt(c["ja_mean_latency_s"])} s'),
            ("looks", "Looks", looks or "-"), ("corrections", "Corrections", str(corrections))]
    attrs = (f'data-eye-contact-bouts="{c["eye_contact_bouts"]}" data-eye-contact-s="{c["eye_contact_s"]:.3f}" '
             f'data-ja-success="{c["ja_success"]}" data-ja-failure="{c["ja_failure"]}" '
             f'data-looks="{esc(json.dumps(c["looks"], sort_keys=True))}" data-corrections="{corrections}"')
    return (f'<table id="gz-counters" {attrs}>'
            + "".join(f'<tr data-counter="{k}"><th>{n}</th><td>{v}</td></tr>' for k, n, v in rows) + "</table>")


def panel_html(request: Request) -> str:
    """The panel as it is now (the page swaps it in)."""
    state = _state(request)
    p = state.get("panel")
    if p is None:
        return '<p class="note">The live panel needs the dashboard (it runs with <code>gazetable run</code>).</p>'
    sid, code = state.get("session_id"), state.get("child_code")
    corrections = view(request).store.count("corrections", int(sid)) if sid is not None else 0
    label = p["label"] or "-"
    colour = p["colour"] if p["target"] else "#999999"
    eye = '<div class="eye" id="gz-eye">EYE CONTACT</div>' if p["eye_contact"] else ""
    now = (f'<div id="gz-now" data-target="{esc(p["target"] or "")}" data-label="{esc(label)}" '
           f'data-eye-contact="{int(p["eye_contact"])}" style="background:{colour};color:{text_colour(colour)}">'
           f'<div class="now-small">now looking at</div><div class="now-big" id="gz-now-label">{esc(label)}</div>'
           f"{eye}</div>")
    alerts = "".join(f'<div class="alert" role="alert">{esc(a)}</div>' for a in p["alerts"])
    w = float(p["window_s"])
    bands = "".join(
        f'<div class="band" data-target="{esc(b["target"])}" title="{esc(b["label"])}" style="left:'
        f'{100 * (w - b["start_ago_s"]) / w:.2f}%;width:{max(100 * (b["start_ago_s"] - b["end_ago_s"]) / w, 0.4):.2f}%;'
        f'background:{b["colour"]}"></div>' for b in p["bands"])
    strip = (f'<div id="gz-strip" aria-label="what the child looked at in the last {w:.0f} s">{bands}</div>'
             f'<div class="axis"><span>{w:.0f} s ago</span><span>now</span></div>')
    buttons = "".join(f'<button data-correct="was" data-target="{esc(t["id"])}" style="background:{t["colour"]};'
                      f'color:{text_colour(t["colour"])}">{i + 1} {esc(t["label"])}</button>'
                      for i, t in enumerate(p["targets"][:9]))
    correct = ('<div class="correct" id="gz-correct"><button data-correct="wrong"><b>W</b>rong</button> '
               f'was looking at: {buttons}</div>' if sid is not None else
               '<p class="note">Start a session to correct decisions.</p>')
    session = (f'<a href="/ui/sessions/{sid}" target="_top">session {sid}</a>, child '
               f'<a href="/ui/children/{esc(code)}" target="_top">{esc(code)}</a>' if sid is not None and code else
               (f'<a href="/ui/sessions/{sid}" target="_top">session {sid}</a>' if sid is not None
                else "no session running"))
    meta = (f'<div class="meta" id="gz-session" data-session="{sid if sid is not None else ""}">{session} · '
            f'{_calibration(request, code)} · <a href="/ui/children" target="_top">children</a></div>')
    return (f'<div id="gz-live" data-session="{sid if sid is not None else ""}">{now}<div id="gz-alerts">{alerts}'
            f"</div>{strip}{_counters(p['counters'], p['labels'], corrections)}{correct}{meta}</div>")


@router.get("/live", response_class=HTMLResponse)
def live_page(request: Request, embed: bool = False) -> HTMLResponse:
    body = (f"<style>{LIVE_CSS}{'main{padding:0 .3em}' if embed else ''}</style>"
            f'<div id="gz-root">{panel_html(request)}</div><div id="gz-msg" role="status"></div>')
    return page("At the table", body, user=user_of(request), script=SCRIPT % POLL_MS, nav=not embed)


@router.get("/live/panel", response_class=HTMLResponse)
def live_panel(request: Request) -> HTMLResponse:
    return HTMLResponse(panel_html(request), headers={"cache-control": "no-store"})


@router.post("/live/corrections", status_code=201)
def live_correction(request: Request, body: LiveCorrection) -> dict[str, Any]:
    """A one-click correction of what the system decides now."""
    state = _state(request)
    sid = state.get("session_id")
    if sid is None:
        raise HTTPException(status_code=409, detail="no session running: start one before correcting")
    panel = state.get("panel") or {}
    stored = store_correction(request, int(sid), kind=body.kind, target=body.target, live=True,
                              system_target=panel.get("target"), live_objects=state.get("objects") or [])
    stored["target_label"] = (panel.get("labels") or {}).get(stored["target"] or "", stored["target"])
    return stored
