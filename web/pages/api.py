"""JSON routes of the therapist's side: corrections, notes, and the summary as a PDF.

A correction goes to the store and then to ``controls.on_correction`` (the running service:
the child's prior learns from one naming an object; a finished session's summary is rewritten).
"""

from __future__ import annotations

import logging
from typing import Any

from fastapi import APIRouter, HTTPException, Request
from fastapi.responses import Response

from gazetable.web.corrections import CorrectionError, correct
from gazetable.web.models import CorrectionIn, NoteIn
from gazetable.web.pages.layout import call, user_of, view
from gazetable.web.routes import SessionId

logger = logging.getLogger(__name__)

router = APIRouter()


def store_correction(request: Request, session_id: int, **kw: Any) -> dict[str, Any]:
    """Check, store and hand on one correction (HTTP errors name the field)."""
    rig = request.app.state.rig
    try:
        stored, confirm = call(correct, view(request), session_id, user=user_of(request),
                               rig_targets=tuple(rig.targets), **kw)
    except CorrectionError as exc:
        raise HTTPException(status_code=exc.status, detail=str(exc)) from None
    hook = request.app.state.controls.on_correction
    if hook is not None:
        hook(stored, confirm)
    return stored


@router.post("/sessions/{session_id}/corrections", status_code=201, tags=["corrections"])
def add_correction(request: Request, session_id: SessionId, body: CorrectionIn) -> dict[str, Any]:
    """Correct the decision at ``t_s`` seconds into the session (now, for a running session):
    ``wrong``, or ``was`` with the target the child looked at. Stored with the user; one naming
    an object teaches the child's prior."""
    return store_correction(request, session_id, kind=body.kind, target=body.target, t_s=body.t_s,
                            note=body.note, live=body.t_s is None)


@router.get("/sessions/{session_id}/corrections", tags=["corrections"])
def list_corrections(request: Request, session_id: SessionId) -> list[dict[str, Any]]:
    call(view(request).session, session_id)
    view(request).audit(user_of(request), "viewed_session", session_id=session_id, detail="corrections")
    return view(request).store.corrections(session_id)


@router.post("/sessions/{session_id}/notes", status_code=201, tags=["sessions"])
def add_note(request: Request, session_id: SessionId, body: NoteIn) -> dict[str, Any]:
    v = view(request)
    call(v.session, session_id)
    text = body.text.strip()
    if not text:
        raise HTTPException(status_code=422, detail="text: empty")
    nid = v.store.add_note(session_id, user=user_of(request), text=text)
    return {"id": nid, "session_id": session_id, "user": user_of(request), "text": text}


@router.get("/sessions/{session_id}/notes", tags=["sessions"])
def list_notes(request: Request, session_id: SessionId) -> list[dict[str, Any]]:
    call(view(request).session, session_id)
    view(request).audit(user_of(request), "viewed_session", session_id=session_id, detail="notes")
    return view(request).store.notes(session_id)


@router.get("/sessions/{session_id}/report.pdf", tags=["reports"],
            responses={200: {"content": {"application/pdf": {}}}})
def report_pdf(request: Request, session_id: SessionId) -> Response:
    """The printable summary (two A4 pages): the one written at the session's end, else made now."""
    v = view(request)
    info = call(v.session, session_id)
    stored = v.store.summary(session_id) if info["state"] != "running" else None
    if stored is not None:
        pdf = stored["pdf"]
    else:
        from gazetable.web.pdf import render_pdf

        pdf = render_pdf(call(v.report_data, session_id))
    v.audit(user_of(request), "exported", session_id=session_id, detail="pdf")
    return Response(pdf, media_type="application/pdf",
                    headers={"content-disposition": f'attachment; filename="session_{session_id}.pdf"'})
