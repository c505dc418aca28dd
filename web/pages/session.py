"""``/ui/sessions/{id}``: one session's summary, downloads, calibration, notes and corrections.

The summary is the report written when the session stopped (web/summary.py); until then the
page links the report as it is now. Past decisions are corrected here: a whole episode with one
click ("wrong", or "was" another target), or any moment by its time into the session.
"""

from __future__ import annotations

import logging

from fastapi import APIRouter, HTTPException, Request
from fastapi.responses import HTMLResponse

from gazetable.core.rig import Rig
from gazetable.web.pages.layout import call, esc, page, table, user_of, view, when
from gazetable.web.report import calibration_lines, corrections_rows, state_note
from gazetable.web.routes import SessionId
from gazetable.web.sessiondata import SessionData

logger = logging.getLogger(__name__)

router = APIRouter(prefix="/ui", include_in_schema=False)

MAX_EPISODE_ROWS = 300  # episodes offered for one-click correction (the newest)


def _downloads(sid: int, data: SessionData) -> str:
    links = [(f"/sessions/{sid}/report", "Report (HTML)", "report"), (f"/sessions/{sid}/report.pdf", "Summary (PDF)", "pdf"),
             (f"/sessions/{sid}/export?format=csv", "Gaze and attention (CSV)", "csv"),
             (f"/sessions/{sid}/export?format=json", "Everything (JSON)", "json")]
    if data.gaze_t_ns.size:
        links.append((f"/sessions/{sid}/export?format=dream", "DREAM 1.1 (JSON)", "dream"))
    return "<p>" + " · ".join(f'<a class="download" data-kind="{k}" href="{h}">{esc(n)}</a>'
                              for h, n, k in links) + "</p>"


def _targets(data: SessionData, rig: Rig) -> list[tuple[str, str]]:
    """What a correction may name: the session's targets and the rig's (robot, therapist)."""
    ids = sorted({*data.labels, *set(data.att_target.astype(str)), *rig.targets})
    return [(t, data.label(t)) for t in ids]


def _target_select(data: SessionData, rig: Rig, *, cls: str) -> str:
    opts = "".join(f'<option value="{esc(t)}">{esc(label)}</option>' for t, label in _targets(data, rig))
    return f'<select class="{cls}">{opts}</select>'


def _episodes(data: SessionData, rig: Rig) -> str:
    eps = [e for e in data.episodes if e.get("kind") in ("fixation", "eye_contact", "look_away")][-MAX_EPISODE_ROWS:]
    if not eps:
        return '<p class="note">No episodes to correct.</p>'
    t0 = data.t0_ns()
    rows = []
    for e in eps:
        mid_s = ((int(e["start_ns"]) + int(e["end_ns"])) / 2 - t0) / 1e9
        rows.append([f"{(int(e['start_ns']) - t0) / 1e9:.1f}", f"{float(e['duration_s']):.1f}", esc(e["kind"]),
                     esc(data.label(str(e["target"]))),
                     f'<span data-t="{mid_s:.3f}"><button class="ep-wrong">wrong</button> '
                     f'{_target_select(data, rig, cls="ep-target")} <button class="ep-was">was this</button></span>'])
    return table(["start (s)", "length (s)", "kind", "target", "correct it"], rows, attrs='id="episodes"',
                 numeric={0, 1})


def _summary(sid: int, data: SessionData, stored: dict | None) -> str:
    if stored is not None:
        return (f'<p class="note">Written {when(stored["created"])} (when the session stopped, and again after each '
                f'later correction).</p><iframe class="summary" id="summary" src="/ui/sessions/{sid}/summary" '
                f'title="Session summary"></iframe>')
    if data.session.get("state") == "running":
        return (f'<p class="note">The summary is written when the session stops; '
                f'<a href="/sessions/{sid}/report">the report as it is now</a>.</p>')
    return (f'<p class="note">No summary stored for this session; <a href="/sessions/{sid}/report">'
            f'the report rendered now</a>.</p>')


SCRIPT = """const SID=%d;
async function gzCorrect(body){try{const c=await gzSend("POST","/sessions/"+SID+"/corrections",body);
 gzSay("corr-msg","Stored correction "+c.id+" at "+c.t_s.toFixed(1)+" s.",true);setTimeout(()=>location.reload(),600)}
 catch(err){gzSay("corr-msg",err.message,false)}}
document.querySelectorAll("#episodes span[data-t]").forEach(s=>{const t=parseFloat(s.dataset.t);
 s.querySelector(".ep-wrong").onclick=()=>gzCorrect({kind:"wrong",t_s:t});
 s.querySelector(".ep-was").onclick=()=>gzCorrect({kind:"was",t_s:t,target:s.querySelector(".ep-target").value})});
document.getElementById("correct-at").onsubmit=e=>{e.preventDefault();const kind=document.getElementById("c-kind").value;
 const body={kind,t_s:parseFloat(document.getElementById("c-t").value)};
 if(kind==="was")body.target=document.querySelector("#correct-at .c-target").value;gzCorrect(body)};
document.getElementById("add-note").onsubmit=async e=>{e.preventDefault();
 try{await gzSend("POST","/sessions/"+SID+"/notes",{text:document.getElementById("note-text").value});location.reload()}
 catch(err){gzSay("note-msg",err.message,false)}};"""


@router.get("/sessions/{session_id}", response_class=HTMLResponse)
def session_page(request: Request, session_id: SessionId) -> HTMLResponse:
    v = view(request)
    rig = request.app.state.rig
    data = call(v.report_data, session_id)
    v.audit(user_of(request), "viewed_session", session_id=session_id, child_code=data.session.get("child_code"),
            detail="session page")
    s = data.session
    code = s.get("child_code")
    child = f'<a href="/ui/children/{esc(code)}">{esc(code)}</a>' if code else "-"
    corr = corrections_rows(data)
    corr_table = (table(["at", "by", "system said", "correction", "made"], [[esc(c) for c in r] for r in corr],
                        attrs='id="corrections"') if corr else '<p class="note">No corrections yet.</p>')
    notes = "".join(f"<p><b>{esc(n['user'])}</b> ({when(n['created'])}): {esc(n['text'])}</p>" for n in data.notes)
    note0 = str(((v.store.session(session_id) or {}).get("config") or {}).get("note") or "")
    body = (f'<h1>Session {session_id}</h1><p>Child {child}; started {when(s.get("started"))}, ended '
            f'{when(s.get("ended"))}; {data.duration_s():.1f} s of data.</p>'
            f'<p id="state" data-state="{esc(s.get("state"))}">{esc(state_note(data))}</p>'
            + (f"<p>{esc(note0)}</p>" if note0 else "")
            + "<h2>Downloads</h2>" + _downloads(session_id, data)
            + "<h2>Summary</h2>" + _summary(session_id, data, v.store.summary(session_id))
            + f"<h2>Corrections ({len(corr)})</h2>" + corr_table
            + '<form id="correct-at"><label>At <input id="c-t" type="number" step="0.1" min="0" required '
              'style="width:6em"> s the system was</label> <select id="c-kind"><option value="wrong">wrong</option>'
              '<option value="was">wrong: the child looked at</option></select> '
            + _target_select(data, rig, cls="c-target") + ' <button>Store</button> <span id="corr-msg"></span></form>'
            + "<h3>Episodes</h3>" + _episodes(data, rig)
            + "<h2>Notes</h2>" + (notes or '<p class="note">No notes yet.</p>')
            + '<form id="add-note"><textarea id="note-text" rows="2" cols="60" required maxlength="2000"></textarea> '
              '<button>Add note</button> <span id="note-msg"></span></form>'
            + "<h2>Calibration</h2>" + "".join(f"<p>{esc(line)}</p>" for line in calibration_lines(data)))
    return page(f"Session {session_id}", body, user=user_of(request), script=SCRIPT % session_id)


@router.get("/sessions/{session_id}/summary", response_class=HTMLResponse)
def stored_summary(request: Request, session_id: SessionId) -> HTMLResponse:
    """The report written when the session stopped."""
    call(view(request).session, session_id)
    stored = view(request).store.summary(session_id)
    if stored is None:
        raise HTTPException(status_code=404, detail=f"session {session_id} has no summary yet (written when it stops)")
    view(request).audit(user_of(request), "viewed_report", session_id=session_id, detail="stored summary")
    return HTMLResponse(stored["html"])
