"""``/ui/children`` (every child: code, last session, calibration) and ``/ui/children/{code}``
(a child's sessions with their attention indices and the trends across sessions)."""

from __future__ import annotations

import json
import logging
from typing import Any

from fastapi import APIRouter, HTTPException, Request
from fastapi.responses import HTMLResponse

from gazetable.web.indices import Indices, fmt, session_indices
from gazetable.web.pages.layout import call, esc, page, table, user_of, view, when
from gazetable.web.pages.trends import Series, trend_svg
from gazetable.web.palette import FIXED, OKABE_ITO
from gazetable.web.storeview import StoreView

logger = logging.getLogger(__name__)

router = APIRouter(prefix="/ui", include_in_schema=False)

SHARE_COLOURS = {"robot": FIXED["robot"], "therapist": FIXED["therapist"], "objects": OKABE_ITO["orange"],
                 "elsewhere": FIXED["elsewhere"]}


def gaze_model_state(v: StoreView, code: str) -> str:
    """'gaze model fitted <date>' or why not."""
    text = v.store.get_child_param(code, "gaze_model")
    if not text:
        return "population gaze model (not calibrated)"
    try:
        return f"gaze model fitted {json.loads(text).get('date') or '(no date)'}"
    except (json.JSONDecodeError, AttributeError):
        return "stored gaze model unreadable"


def session_indices_of(v: StoreView, session_ids: list[int]) -> dict[int, Indices]:
    """Indices per session: the stored summary's, else computed now (running, or not summarised)."""
    stored = v.store.summary_indices()
    out: dict[int, Indices] = {}
    for sid in session_ids:
        if sid in stored:
            out[sid] = Indices.from_dict(stored[sid])
        else:
            out[sid] = session_indices(v.report_data(sid))
    return out


@router.get("/children", response_class=HTMLResponse)
def children_page(request: Request) -> HTMLResponse:
    v = view(request)
    children = call(v.list_children)
    sessions = call(v.list_sessions)
    last: dict[str, dict[str, Any]] = {}
    for s in sessions:
        if s["child_code"]:
            last[s["child_code"]] = s  # list_sessions is in id order: the last one wins
    rows = []
    for c in children:
        code = c["code"]
        s = last.get(code)
        last_cell = (f'<a href="/ui/sessions/{s["session_id"]}">session {s["session_id"]}</a> '
                     f'{when(s["started"])} ({esc(s["state"])})') if s else '<span class="note">none yet</span>'
        rows.append([f'<a href="/ui/children/{esc(code)}">{esc(code)}</a>', str(c["sessions"]), last_cell,
                     esc(gaze_model_state(v, code))])
    body = ("<h1>Children</h1>" + (table(["code", "sessions", "last session", "calibration"], rows,
                                         attrs='id="children"', numeric={1}) if rows else
                                   '<p class="note">No children yet: add one below.</p>')
            + '<h2>Add a child</h2><p class="note">A pseudonymous code only (letters, digits, - and _), never a '
              'name.</p><form id="add-child"><input id="code" required pattern="[A-Za-z0-9_-]{2,32}" '
              'placeholder="e.g. C07"> <button>Add</button> <span id="add-msg"></span></form>')
    script = """document.getElementById("add-child").onsubmit=async e=>{e.preventDefault();
 const code=document.getElementById("code").value.trim();
 try{await gzSend("POST","/children",{code});location.href="/ui/children/"+encodeURIComponent(code)}
 catch(err){gzSay("add-msg",err.message,false)}};"""
    return page("Children", body, user=user_of(request), script=script)


def _session_rows(sessions: list[dict[str, Any]], ix: dict[int, Indices]) -> list[list[str]]:
    rows = []
    for s in sessions:
        i = ix[s["session_id"]]
        share = " / ".join(fmt(i.share.get(g), percent=True) for g in SHARE_COLOURS) if i.has_data else "no data"
        rows.append([f'<a href="/ui/sessions/{s["session_id"]}">{s["session_id"]}</a>', when(s["started"]),
                     esc(s["state"]), f"{i.duration_s:.0f} s", share, f"{i.eye_contact_bouts}",
                     fmt(i.eye_contact_per_min), fmt(i.eye_contact_mean_s),
                     f"{i.ja_followed}/{i.ja_cues}" if i.ja_cues else "-", fmt(i.ja_latency_s), str(i.corrections)])
    return rows


def _plots(sessions: list[dict[str, Any]], ix: dict[int, Indices]) -> str:
    xs = [(s["session_id"], f'#{s["session_id"]}') for s in sessions]
    order = [ix[s["session_id"]] for s in sessions]

    def per(fn: Any) -> list[float | None]:
        return [fn(i) if i.has_data else None for i in order]

    share = [Series(g, c, per(lambda i, g=g: i.share.get(g, 0.0))) for g, c in SHARE_COLOURS.items()]
    return '<div class="plots">' + "".join([
        trend_svg("Share of time", xs, share, percent=True, y_max=100),
        trend_svg("Eye-contact bouts per minute", xs, [Series("bouts/min", FIXED["robot"],
                                                              per(lambda i: i.eye_contact_per_min))]),
        trend_svg("Mean eye-contact duration (s)", xs, [Series("mean s", FIXED["robot"],
                                                               per(lambda i: i.eye_contact_mean_s))]),
        trend_svg("Joint attention: cues followed", xs, [Series("followed", OKABE_ITO["bluish_green"],
                                                                per(lambda i: i.ja_success_rate))],
                  percent=True, y_max=100),
        trend_svg("Joint attention latency (s)", xs, [Series("latency", OKABE_ITO["bluish_green"],
                                                             per(lambda i: i.ja_latency_s))]),
        trend_svg("Corrections by the therapist", xs, [Series("corrections", FIXED["therapist"],
                                                              [float(i.corrections) for i in order])]),
    ]) + "</div>"


@router.get("/children/{code}", response_class=HTMLResponse)
def child_page(request: Request, code: str) -> HTMLResponse:
    v = view(request)
    if not any(c["code"] == code for c in call(v.list_children)):
        raise HTTPException(status_code=404, detail=f"no child {code!r} in the store")
    sessions = call(v.list_sessions, child_code=code)
    ids = [s["session_id"] for s in sessions]
    ix = session_indices_of(v, ids)
    v.audit(user_of(request), "viewed_session", child_code=code, detail=f"child's page: sessions {ids}")
    with_data = sum(1 for i in ix.values() if i.has_data)
    head = (f"<h1>Child {esc(code)}</h1><p>{len(sessions)} session(s), {with_data} with data; "
            f"{esc(gaze_model_state(v, code))}.</p>")
    if not sessions:
        return page(f"Child {code}", head + '<p class="note">No sessions yet.</p>', user=user_of(request))
    note = ('<p class="note">One session so far: the trends start with the next one.</p>' if len(sessions) == 1
            else "")
    headers = ["session", "started", "state", "length", "share robot / therapist / objects / elsewhere",
               "eye-contact bouts", "per min", "mean (s)", "joint attention", "latency (s)", "corrections"]
    body = (head + "<h2>Sessions</h2>" + table(headers, _session_rows(sessions, ix), attrs='id="sessions"',
                                                numeric={3, 5, 6, 7, 9, 10})
            + "<h2>Across sessions</h2>" + note + _plots(sessions, ix))
    return page(f"Child {code}", body, user=user_of(request))
