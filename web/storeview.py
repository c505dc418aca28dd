"""What the web layer needs from the service's ``Store``, in the shapes the routes answer with.

The store returns rows as dicts and wire objects; this view turns them into the API's shapes,
raises :class:`StoreViewError` (with an HTTP status) for unknown children and sessions, and
adds the file side of erasure: recordings under ``recordings_dir`` named after the session.
"""

from __future__ import annotations

import json
import logging
import shutil
from pathlib import Path
from typing import Any

import numpy as np

from gazetable.core.types import Marker
from gazetable.web.sessiondata import SessionData

logger = logging.getLogger(__name__)

# Folder names a session's recording may have under recordings_dir.
RECORDING_NAMES = ("session_{id}", "{id}")


class StoreViewError(LookupError):
    """Not found (404) or conflict (409); the message names the child or session."""

    def __init__(self, message: str, *, status: int = 404) -> None:
        super().__init__(message)
        self.status = status


def _config(d: dict[str, Any]) -> dict[str, Any]:
    cfg = d.get("config", d.get("config_json", {}))
    if isinstance(cfg, str):
        try:
            cfg = json.loads(cfg or "{}")
        except json.JSONDecodeError:
            cfg = {}
    return cfg if isinstance(cfg, dict) else {}


def session_out(d: dict[str, Any]) -> dict[str, Any]:
    """A store session row as :class:`~gazetable.web.models.SessionOut` fields."""
    cfg = _config(d)
    sid = d.get("session_id", d.get("id"))
    extra = {k: d[k] for k in ("table_id", "start_ns", "end_ns", "stop_reason") if k in d}
    return {"session_id": int(sid), "child_code": d.get("child_code"), "state": str(d.get("state", "")),
            "started": d.get("started"), "ended": d.get("ended"), "allow_video": bool(cfg.get("allow_video", False)),
            "extra": extra}


def session_calibration(row: dict[str, Any], store: Any) -> dict[str, Any]:
    """The calibration a session ran with: its rig (name, date, per-sensor reprojection error)
    and the child's gaze model (date), from the session row and the child's parameters."""
    rig = row.get("rig") if isinstance(row.get("rig"), dict) else {}
    sensors = {sid: {"role": s.get("role", ""), "rms_px": s.get("rms_px"), "date": s.get("date", "")}
               for sid, s in (rig.get("sensors") or {}).items() if isinstance(s, dict)}
    out: dict[str, Any] = {"rig_name": rig.get("name", ""), "rig_date": rig.get("date", ""), "sensors": sensors,
                           "gaze_model": None}
    code = row.get("child_code")
    text = store.get_child_param(code, "gaze_model") if code else None
    if text:
        try:
            out["gaze_model"] = json.loads(text)
        except json.JSONDecodeError:
            logger.warning("child %s: stored gaze_model is not JSON; shown as missing", code)
    return out


class StoreView:
    """Routes' access to the store (reads on the store's reader, writes on its writer thread)."""

    def __init__(self, store: Any, *, recordings_dir: str | Path | None = None) -> None:
        self.store = store
        self.recordings_dir = Path(recordings_dir) if recordings_dir is not None else None

    # -- children ------------------------------------------------------------------------------
    def list_children(self) -> list[dict[str, Any]]:
        counts: dict[str, int] = {}
        for s in self.store.list_sessions():
            code = s.get("child_code")
            if code:
                counts[code] = counts.get(code, 0) + 1
        return [{"code": c["code"], "created": c.get("created"), "sessions": counts.get(c["code"], 0)}
                for c in self.store.list_children()]

    def _child_exists(self, code: str) -> bool:
        return any(c["code"] == code for c in self.store.list_children())

    def create_child(self, code: str, *, note: str = "") -> dict[str, Any]:
        if self._child_exists(code):
            raise StoreViewError(f"child {code!r} already exists", status=409)
        self.store.ensure_child(code)
        if note:
            self.store.set_child_param(code, "note", json.dumps(note))
        return next(c for c in self.list_children() if c["code"] == code)

    def erase_child(self, code: str, *, who: str) -> dict[str, int]:
        """Every row of the child (the store) and every recording folder of their sessions; the
        erasure's audit row (counts only) commits with the rows."""
        if not self._child_exists(code):
            raise StoreViewError(f"no child {code!r} in the store")
        sessions = self.store.list_sessions(child_code=code)
        running = [session_out(s)["session_id"] for s in sessions if s.get("state") == "running"]
        if running:
            raise StoreViewError(f"child {code!r} has session {running[0]} running; stop it before erasing",
                                 status=409)
        folders = self._recordings([session_out(s)["session_id"] for s in sessions])
        files = sum(1 for f in folders for p in f.rglob("*") if p.is_file())
        erased = dict(self.store.erase_child(code, who=who, detail=f"recording files {files}" if files else ""))
        for folder in folders:
            shutil.rmtree(folder)
            logger.info("erased recording %s", folder)
        erased["recording_files"] = files
        return erased

    def _recordings(self, session_ids: list[int]) -> list[Path]:
        if self.recordings_dir is None:
            return []
        return [self.recordings_dir / pattern.format(id=sid) for sid in session_ids for pattern in RECORDING_NAMES
                if (self.recordings_dir / pattern.format(id=sid)).is_dir()]

    def audit(self, who: str, action: str, *, session_id: int | None = None, child_code: str | None = None,
              detail: str = "") -> None:
        """An access to a child's data, in the store's audit log (the session's child when not given)."""
        if child_code is None and session_id is not None:
            row = self.store.session(session_id)
            child_code = row.get("child_code") if row else None
        self.store.add_audit(who=who, action=action, child_code=child_code, session_id=session_id, detail=detail)

    # -- sessions ------------------------------------------------------------------------------
    def list_sessions(self, *, child_code: str | None = None) -> list[dict[str, Any]]:
        if child_code is not None and not self._child_exists(child_code):
            raise StoreViewError(f"no child {child_code!r} in the store")
        return [session_out(s) for s in self.store.list_sessions(child_code=child_code)]

    def _session_row(self, session_id: int) -> dict[str, Any]:
        row = self.store.session(session_id)
        if row is None:
            raise StoreViewError(f"no session {session_id} in the store")
        return row

    def session(self, session_id: int) -> dict[str, Any]:
        return session_out(self._session_row(session_id))

    def start_session(self, child_code: str, *, allow_video: bool = False, note: str = "") -> int:
        if not self._child_exists(child_code):
            raise StoreViewError(f"no child {child_code!r}: create it with POST /children first")
        running = [s for s in self.store.list_sessions() if s.get("state") == "running"]
        if running:
            raise StoreViewError(f"session {session_out(running[0])['session_id']} is still running; stop it first",
                                 status=409)
        return int(self.store.start_session(child_code=child_code,
                                            config={"allow_video": allow_video, "note": note}))

    def stop_session(self, session_id: int) -> None:
        row = self._session_row(session_id)
        if row.get("state") != "running":
            raise StoreViewError(f"session {session_id} is not running (state {row.get('state')!r})", status=409)
        self.store.end_session(session_id, state="finished", reason="stopped from the API")

    def session_detail(self, session_id: int) -> dict[str, Any]:
        out = self.session(session_id)
        out["counts"] = {t: int(self.store.count(t, session_id))
                         for t in ("gaze_samples", "attention", "episodes", "markers", "cues")}
        out["episodes"] = [e.to_dict() for e in self.store.episodes(session_id)]
        out["markers"] = [m.to_dict() for m in self.store.markers(session_id)]
        return out

    def add_marker(self, session_id: int, marker: Marker) -> None:
        row = self._session_row(session_id)
        if row.get("state") != "running":
            raise StoreViewError(f"session {session_id} is not running; markers go to a running session",
                                 status=409)
        self.store.add_marker(session_id, marker)

    def label_object(self, session_id: int, object_id: str, label: str) -> None:
        self.store.add_label(session_id, object_id, label, source="api")

    def latest_calibration(self) -> dict[str, Any] | None:
        cals = self.store.calibrations()
        if not cals:
            return None
        last = dict(cals[-1])
        last.pop("rig_json", None)
        last.pop("rig", None)
        return last

    # -- whole-session reads -------------------------------------------------------------------
    def report_data(self, session_id: int) -> SessionData:
        """The session in columns (the store flushes nothing here: reads see committed rows)."""
        info = self.session(session_id)
        info.update({k: v for k, v in self._session_row(session_id).items() if k in ("start_ns", "end_ns")})
        data = SessionData(session=info)
        rays = self.store.gaze_samples(session_id)
        if rays:
            data.gaze_t_ns = np.array([g.t_ns for g in rays], dtype=np.int64)
            data.gaze_origin_mm = np.array([g.origin_mm for g in rays], dtype=float)
            data.gaze_direction = np.array([g.direction for g in rays], dtype=float)
            data.gaze_confidence = np.array([g.confidence for g in rays], dtype=float)
            data.gaze_sensor = np.array([g.sensor_id for g in rays], dtype=object)
            data.gaze_source = np.array([g.source for g in rays], dtype=object)
        att = self.store.attention(session_id)
        if att:
            data.att_t_ns = np.array([a.t_ns for a in att], dtype=np.int64)
            data.att_target = np.array([a.map_target for a in att], dtype=object)
            data.att_probability = np.array([a.map_probability for a in att], dtype=float)
            data.att_valid = np.array([a.gaze_confidence > 0 for a in att], dtype=bool)
        data.episodes = [e.to_dict() for e in self.store.episodes(session_id)]
        data.markers = [m.to_dict() for m in self.store.markers(session_id)]
        data.cues = [c.to_dict() for c in self.store.cues(session_id)]
        data.labels = {o.object_id: o.label for o in self.store.objects(session_id) if o.label}
        rig = self._session_row(session_id).get("rig") or {}
        for tid, t in (rig.get("targets") or {}).items():  # the robot and the therapist, as the rig names them
            if isinstance(t, dict) and t.get("label"):
                data.labels.setdefault(tid, str(t["label"]))
        data.corrections = self.store.corrections(session_id)
        data.notes = self.store.notes(session_id)
        data.calibration = session_calibration(self._session_row(session_id), self.store)
        return data
