"""REST routes: children, sessions, markers, objects, calibration, reports and export.

Every route reads and writes through the StoreView; changes the live pipeline must know about
also go through ``app.state.controls``. Bad input is a 422 whose ``detail`` names the field;
a missing child or session is a 404 naming it.
"""

from __future__ import annotations

import json
import logging
import time
from typing import Annotated, Any, Literal

from fastapi import APIRouter, Depends, HTTPException, Path, Query, Request
from fastapi.responses import HTMLResponse, Response

from gazetable.core.types import Marker
from gazetable.web.admin import ADMIN_TAG, require_admin
from gazetable.web.labels import LabelError, check_label
from gazetable.web.models import (CalibrationStatus, ChildCreate, ChildOut, EraseRequest, EraseResponse, MarkerIn,
                                  MarkerOut, ObjectLabel, ObjectOut, SessionDetail, SessionOut, SessionStart)
from gazetable.web.storeview import StoreView, StoreViewError

logger = logging.getLogger(__name__)

router = APIRouter()

# SQLite integers are 64-bit: a larger id is a 422 naming the field, not an OverflowError (500).
SessionId = Annotated[int, Path(ge=1, le=2**63 - 1, description="Session id.")]


def _view(request: Request) -> StoreView:
    return request.app.state.view


def _who(request: Request) -> str:
    return str(request.scope["state"]["user"])


def _call(fn: Any, *args: Any, **kwargs: Any) -> Any:
    """Turn the view's 'not found' / 'conflict' errors into HTTP answers with their message."""
    try:
        return fn(*args, **kwargs)
    except StoreViewError as exc:
        raise HTTPException(status_code=exc.status, detail=str(exc)) from None


@router.get("/children", response_model=list[ChildOut], tags=["children"])
def list_children(request: Request) -> list[ChildOut]:
    return [ChildOut.model_validate(c) for c in _call(_view(request).list_children)]


@router.post("/children", response_model=ChildOut, status_code=201, tags=["children"])
def create_child(request: Request, body: ChildCreate) -> ChildOut:
    """Add a child by pseudonymous code (409 if the code exists)."""
    return ChildOut.model_validate(_call(_view(request).create_child, body.code, note=body.note))


@router.post("/children/{code}/erase", response_model=EraseResponse, tags=["children", ADMIN_TAG],
             dependencies=[Depends(require_admin)], responses={403: {"description": "admin role needed"}})
def erase_child(request: Request, code: str, body: EraseRequest) -> EraseResponse:
    """Remove every row and file of one child (admins only). ``confirm`` must repeat the code."""
    if body.confirm != code:
        raise HTTPException(status_code=422, detail=f"confirm: must equal the child's code {code!r} to erase")
    erased = _call(_view(request).erase_child, code, who=_who(request))
    logger.info("child %s erased by %s: %s", code, _who(request), erased)
    return EraseResponse(code=code, erased=erased)


@router.get("/sessions", response_model=list[SessionOut], tags=["sessions"])
def list_sessions(request: Request, child_code: str | None = Query(default=None, max_length=32)) -> list[SessionOut]:
    return [SessionOut.model_validate(s) for s in _call(_view(request).list_sessions, child_code=child_code)]


@router.post("/sessions", response_model=SessionOut, status_code=201, tags=["sessions"])
def start_session(request: Request, body: SessionStart) -> SessionOut:
    """Start a session for a known child; the running pipeline is told through its hook."""
    view = _view(request)
    sid = _call(view.start_session, body.child_code, allow_video=body.allow_video, note=body.note)
    hook = request.app.state.controls.on_session_start
    if hook is not None:
        hook(sid, body.child_code, body.allow_video)
    return SessionOut.model_validate(_call(view.session, sid))


@router.post("/sessions/{session_id}/stop", response_model=SessionOut, tags=["sessions"])
def stop_session(request: Request, session_id: SessionId) -> SessionOut:
    view = _view(request)
    _call(view.stop_session, session_id)
    hook = request.app.state.controls.on_session_stop
    if hook is not None:
        hook(session_id)
    return SessionOut.model_validate(_call(view.session, session_id))


@router.get("/sessions/{session_id}", response_model=SessionDetail, tags=["sessions"])
def session_detail(request: Request, session_id: SessionId) -> SessionDetail:
    """A session's counts, episodes and markers (the view is in the audit log)."""
    out = SessionDetail.model_validate(_call(_view(request).session_detail, session_id))
    _view(request).audit(_who(request), "viewed_session", session_id=session_id, child_code=out.child_code)
    return out


@router.post("/sessions/{session_id}/markers", response_model=MarkerOut, status_code=201, tags=["markers"])
def add_marker(request: Request, session_id: SessionId, body: MarkerIn) -> MarkerOut:
    """A trial marker from the therapist (source ``api``); stored and handed to the pipeline."""
    marker = Marker(t_ns=body.t_ns if body.t_ns is not None else time.monotonic_ns(), kind=body.kind,
                    source="api", note=body.note, target_id=body.target_id)
    _call(_view(request).add_marker, session_id, marker)
    hook = request.app.state.controls.on_marker
    if hook is not None:
        hook(marker)
    return MarkerOut(session_id=session_id, marker=marker.to_dict())


@router.get("/objects", response_model=list[ObjectOut], tags=["objects"])
def list_objects(request: Request) -> list[ObjectOut]:
    """The objects the pipeline sees now, with their labels."""
    objs = request.app.state.state_provider().get("objects") or []
    return [ObjectOut(object_id=str(o["object_id"]), label=str(o.get("label", "")),
                      centroid_mm=o.get("centroid_mm"), extent_mm=o.get("extent_mm"),
                      kind=str(o.get("kind", "object"))) for o in objs]


@router.put("/objects/{object_id}/label", response_model=ObjectOut, tags=["objects"])
def label_object(request: Request, object_id: str, body: ObjectLabel) -> ObjectOut:
    """Rename an object; stored with the running session (if any) and pushed to the pipeline."""
    state = request.app.state.state_provider()
    known = {str(o["object_id"]): o for o in state.get("objects") or []}
    if object_id not in known:
        raise HTTPException(status_code=404, detail=f"object {object_id!r} is not on the table now "
                            f"(known: {sorted(known)})")
    try:
        label = check_label(body.label, object_id=object_id, objects=known.values())
    except LabelError as exc:
        raise HTTPException(status_code=exc.status, detail=str(exc)) from None
    sid = state.get("session_id")
    if sid is not None:
        _call(_view(request).label_object, int(sid), object_id, label)
    hook = request.app.state.controls.on_object_label
    if hook is not None:
        hook(object_id, label)
    o = known[object_id]
    return ObjectOut(object_id=object_id, label=label, centroid_mm=o.get("centroid_mm"),
                     extent_mm=o.get("extent_mm"), kind=str(o.get("kind", "object")))


@router.get("/calibration", response_model=CalibrationStatus, tags=["calibration"])
def calibration_status(request: Request) -> CalibrationStatus:
    rig = request.app.state.rig
    sensors = {sid: {"role": s.role, "model": s.model, "width": s.camera.width, "height": s.camera.height,
                     "rms_px": s.rms_px, "date": s.date} for sid, s in rig.sensors.items()}
    return CalibrationStatus(rig_name=rig.name, rig_date=rig.date, sensors=sensors,
                             latest=_call(_view(request).latest_calibration))


@router.get("/sessions/{session_id}/report", response_class=HTMLResponse, tags=["reports"])
def session_report(request: Request, session_id: SessionId) -> HTMLResponse:
    """A self-contained HTML report with embedded plots."""
    from gazetable.web.report import render_report

    data = _call(_view(request).report_data, session_id)
    page = HTMLResponse(render_report(data))
    _view(request).audit(_who(request), "viewed_report", session_id=session_id)
    return page


@router.get("/sessions/{session_id}/export", tags=["reports"])
def export_session(request: Request, session_id: SessionId,
                   format: Literal["csv", "json", "dream"] = Query(default="csv")) -> Response:
    """Gaze samples with the attention decision per frame (CSV or JSON), or a DREAM 1.1 document
    (the export is in the audit log)."""
    view = _view(request)
    out = _export(request, view, session_id, format)
    view.audit(_who(request), "exported", session_id=session_id, detail=format)
    return out


def _export(request: Request, view: StoreView, session_id: int, format: str) -> Response:
    if format == "dream":
        from gazetable.drivers.dream import build_dream, dream_transform

        info = _call(view.session, session_id)
        rays = view.store.gaze_samples(session_id)
        if not rays:
            raise HTTPException(status_code=404, detail=f"session {session_id} has no gaze samples to export")
        meta = {"task": "gazetable", "participant": {"id": int(session_id)}, "date": str(info.get("started") or ""),
                "condition": None}
        doc = build_dream(rays, T_table_dream=dream_transform(rig=request.app.state.rig), meta=meta)
        return Response(json.dumps(doc), media_type="application/json",
                        headers={"content-disposition": f'attachment; filename="session_{session_id}.dream.json"'})
    data = _call(view.report_data, session_id)
    if format == "json":
        return Response(data.to_json(), media_type="application/json",
                        headers={"content-disposition": f'attachment; filename="session_{session_id}.json"'})
    return Response(data.to_csv(), media_type="text/csv",
                    headers={"content-disposition": f'attachment; filename="session_{session_id}.csv"'})
