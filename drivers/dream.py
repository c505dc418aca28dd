"""DREAM format (github.com/dream2020/data) in and out.

A DREAM session holds per-frame arrays: a 10-joint skeleton (mm, with confidence), head and
eye heading vectors, all in one Cartesian frame, the frame of the sensor that measured them.
``T_table_dream`` maps that frame into our table frame; the default puts it at the default
rig's ``oak_child`` camera (OpenCV axes; ``axes="kinect"`` flips x and y for Kinect camera
space). Nulls (features not seen) stay nulls both ways, and every array keeps its length.
"""

from __future__ import annotations

import json
import logging
import math
from datetime import datetime, timezone
from pathlib import Path
from typing import Any, Literal, Mapping, Sequence

import jsonschema
import numpy as np

from gazetable.core.geometry import Pose
from gazetable.core.rig import Rig, default_rig
from gazetable.core.types import GazeRay

logger = logging.getLogger(__name__)

JOINTS = ("elbow_left", "elbow_right", "hand_left", "hand_right", "head", "sholder_center",
          "sholder_left", "sholder_right", "wrist_left", "wrist_right")
DreamVersion = Literal["1.0", "1.1"]
Axes = Literal["opencv", "kinect"]
SENSOR_ID = "dream"
NO_EYE = "dream: no eye_gaze"


class DreamError(ValueError):
    """A file that is not (valid) DREAM; the message names the file and the field."""


def dream_transform(*, rig: Rig | None = None, sensor_id: str = "oak_child",
                    axes: Axes = "opencv") -> Pose:
    """``T_table_dream``: DREAM coordinates taken as ``sensor_id``'s camera frame."""
    spec = (rig or default_rig()).sensor(sensor_id)
    flip = np.diag([-1.0, -1.0, 1.0]) if axes == "kinect" else np.eye(3)
    return spec.T_table_sensor @ Pose(flip, np.zeros(3))


def _arr(values: Any, where: str) -> np.ndarray:
    if not isinstance(values, list):
        raise DreamError(f"{where}: expected an array, got {type(values).__name__}")
    try:
        return np.array([math.nan if v is None else v for v in values], dtype=np.float64)
    except (TypeError, ValueError) as exc:
        raise DreamError(f"{where}: non-numeric entry ({exc})") from exc


def _lst(a: np.ndarray) -> list[float | None]:
    return [None if not math.isfinite(v) else float(v) for v in a.tolist()]


def validate(doc: Mapping[str, Any], schema_path: str | Path, *, lenient_date: bool = False
             ) -> list[str]:
    """Errors of ``doc`` against a DREAM schema file, with format checking on.

    ``lenient_date`` drops the one error the published sample has: a ``date`` without a time
    zone that is otherwise a valid ISO date-time.
    """
    path = Path(schema_path)
    try:
        schema = json.loads(path.read_text(encoding="utf-8"))
    except (OSError, json.JSONDecodeError) as exc:
        raise DreamError(f"{path}: cannot read the DREAM schema: {exc}") from exc
    cls = jsonschema.validators.validator_for(schema)
    validator = cls(schema, format_checker=cls.FORMAT_CHECKER)
    errors = []
    for err in validator.iter_errors(doc):
        where = "/".join(str(p) for p in err.absolute_path) or "(root)"
        if lenient_date and where == "date" and err.validator == "format":
            try:
                datetime.fromisoformat(str(doc["date"]))
                logger.info("DREAM date %r has no time zone; accepted as is", doc["date"])
                continue
            except ValueError:
                pass
        errors.append(f"{where}: {err.message[:200]}")
    return errors


def load_dream(path: str | Path) -> dict[str, Any]:
    """Read a DREAM JSON file and check its structure (not the schema; see :func:`validate`)."""
    p = Path(path)
    try:
        doc = json.loads(p.read_text(encoding="utf-8"))
    except (OSError, UnicodeDecodeError) as exc:
        raise DreamError(f"{p}: cannot read: {exc}") from exc
    except json.JSONDecodeError as exc:
        raise DreamError(f"{p}: not DREAM (not JSON: {exc})") from exc
    if not isinstance(doc, dict):
        raise DreamError(f"{p}: not DREAM (top level is {type(doc).__name__}, not an object)")
    missing = [k for k in ("eye_gaze", "head_gaze", "skeleton", "frame_rate") if k not in doc]
    if missing:
        raise DreamError(f"{p}: not DREAM (missing {', '.join(missing)})")
    return doc


def dream_arrays(doc: Mapping[str, Any], *, source: str = "<dream>") -> dict[str, np.ndarray]:
    """All arrays as float (N,) with NaN for null: ``eye``/``head_gaze`` (N,3), joints (N,4)."""
    comps: dict[str, list[np.ndarray]] = {}
    for key in ("eye_gaze", "head_gaze"):
        g = doc[key]
        if not isinstance(g, dict):
            raise DreamError(f"{source}: {key} is not an object")
        comps[key] = [_arr(g.get(c), f"{source}: {key}.{c}") for c in ("rx", "ry", "rz")]
    skel = doc["skeleton"]
    if not isinstance(skel, dict):
        raise DreamError(f"{source}: skeleton is not an object")
    for j in JOINTS:
        d = skel.get(j)
        if not isinstance(d, dict):
            raise DreamError(f"{source}: skeleton.{j} missing")
        comps[j] = [_arr(d.get(c), f"{source}: skeleton.{j}.{c}")
                    for c in ("x", "y", "z", "confidence")]
    n = {k: sorted({len(a) for a in v}) for k, v in comps.items()}
    if len({x for v in n.values() for x in v}) != 1:
        bad = {k: v for k, v in n.items() if len(v) > 1 or v != n["eye_gaze"]}
        raise DreamError(f"{source}: arrays differ in length (eye_gaze {n['eye_gaze']}, "
                         f"differing: {bad})")
    out = {k: np.stack(v, axis=1) for k, v in comps.items()}
    fr = doc["frame_rate"]
    if isinstance(fr, bool) or not isinstance(fr, (int, float)) or not fr > 0:
        raise DreamError(f"{source}: frame_rate must be a positive number, got {fr!r}")
    return out


def to_table(arrays: Mapping[str, np.ndarray], T_table_dream: Pose) -> dict[str, np.ndarray]:
    """Positions and headings mapped into the table frame (NaN rows stay NaN)."""
    out = {}
    for k, a in arrays.items():
        if k in ("eye_gaze", "head_gaze"):
            out[k] = T_table_dream.rotate(a)
        else:
            out[k] = np.concatenate([T_table_dream.apply(a[:, :3]), a[:, 3:]], axis=1)
    return out


def gaze_rays(table: Mapping[str, np.ndarray], *, frame_rate: float, t0_ns: int = 0,
              fallback_origin_mm: np.ndarray | None = None) -> list[GazeRay]:
    """One GazeRay per frame. Eye gaze is the direction; without it the head gaze is used
    (reason says so); without either the ray has ``source="none"`` and NaN direction."""
    eye, head_g, head = table["eye_gaze"], table["head_gaze"], table["head"]
    n = len(eye)
    t_ns = t0_ns + np.round(np.arange(n) * (1e9 / frame_rate)).astype(np.int64)
    eye_ok = np.isfinite(eye).all(axis=1)
    hg_ok = np.isfinite(head_g).all(axis=1)
    pos_ok = np.isfinite(head[:, :3]).all(axis=1)
    direction = np.where(eye_ok[:, None], eye, head_g)
    norm = np.linalg.norm(direction, axis=1, keepdims=True)
    direction = direction / np.where(norm > 0, norm, np.nan)
    fb = np.asarray(fallback_origin_mm if fallback_origin_mm is not None
                    else default_rig().child_eye_mm, float)
    origin = np.where(pos_ok[:, None], head[:, :3], fb)
    conf = np.where(eye_ok, 1.0, np.where(hg_ok, 0.5, 0.0))
    conf = np.where(pos_ok, conf, conf * 0.5)
    conf *= np.where(np.isfinite(head[:, 3]), np.clip(head[:, 3], 0, 1), 1.0)
    rays = []
    for i in range(n):  # building the n message objects; all maths above is vectorised
        why = [] if eye_ok[i] else ([NO_EYE + ", head_gaze used"] if hg_ok[i] else [NO_EYE])
        if not pos_ok[i]:
            why.append("dream: no head position, nominal eye point")
        rays.append(GazeRay(
            int(t_ns[i]), tuple(origin[i]), tuple(direction[i]), float(conf[i]), SENSOR_ID,
            "face" if (eye_ok[i] or hg_ok[i]) else "none",
            head_direction=tuple(head_g[i]) if hg_ok[i] else None, reason="; ".join(why)))
    return rays


def _date_rfc3339(date: Any) -> str:
    if isinstance(date, str):
        try:
            d = datetime.fromisoformat(date)
            if d.tzinfo is None:  # the sample's date; no zone known, UTC assumed on export
                d = d.replace(tzinfo=timezone.utc)
            return d.isoformat()
        except ValueError:
            logger.warning("DREAM date %r unreadable; export uses now", date)
    return datetime.now(timezone.utc).isoformat()


def build_dream(rays: Sequence[GazeRay], *, T_table_dream: Pose,
                skeleton_table: Mapping[str, np.ndarray] | None = None,
                meta: Mapping[str, Any] | None = None, frame_rate: float | None = None,
                version: DreamVersion = "1.1") -> dict[str, Any]:
    """A DREAM document from our rays (and a table-frame skeleton, if the session has one).

    Without a skeleton only ``head`` is filled (from each ray's origin); other joints are null.
    """
    meta = dict(meta or {})
    n = len(rays)
    inv = T_table_dream.inverse()
    d = np.array([r.direction for r in rays], float).reshape(n, 3)
    usable = np.array([r.source != "none" for r in rays], bool)
    eye_ok = usable & np.array([not r.reason.startswith(NO_EYE) for r in rays], bool)
    eye = np.where(eye_ok[:, None], inv.rotate(d), np.nan)
    hd = np.array([r.head_direction if r.head_direction is not None else (math.nan,) * 3
                   for r in rays], float).reshape(n, 3)
    head_g = inv.rotate(hd)
    if frame_rate is None:
        t = np.array([r.t_ns for r in rays], np.int64)
        frame_rate = float(1e9 / np.median(np.diff(t))) if n > 1 else 30.0
    skel: dict[str, dict[str, list[float | None]]] = {}
    for j in JOINTS:
        if skeleton_table is not None and j in skeleton_table:
            a = np.asarray(skeleton_table[j], float)
            xyz, conf = inv.apply(a[:, :3]), a[:, 3]
        elif j == "head" and n:
            o = np.array([r.origin_mm for r in rays], float)
            xyz, conf = inv.apply(o), np.array([r.confidence for r in rays], float)
        else:
            xyz, conf = np.full((n, 3), np.nan), np.full(n, np.nan)
        skel[j] = {"x": _lst(xyz[:, 0]), "y": _lst(xyz[:, 1]), "z": _lst(xyz[:, 2]),
                   "confidence": _lst(conf)}
    clip = lambda a: np.clip(a, -1.0, 1.0)  # noqa: E731  (rounding may exceed the unit bound)
    participant = dict(meta.get("participant") or {"id": 0})
    doc: dict[str, Any] = {
        "date": _date_rfc3339(meta.get("date")),
        "ados": meta.get("ados", {}),
        "condition": meta.get("condition"),
        "task": str(meta.get("task", "gazetable")),
        "participant": participant,
        "frame_rate": round(float(frame_rate), 6),
        "eye_gaze": {c: _lst(clip(eye[:, i])) for i, c in enumerate(("rx", "ry", "rz"))},
        "head_gaze": {c: _lst(clip(head_g[:, i])) for i, c in enumerate(("rx", "ry", "rz"))},
        "skeleton": skel,
    }
    if version == "1.0":
        missing = [k for k in ("condition",) if doc[k] not in ("RET", "SHT")]
        if missing or "ageInMonths" in participant or not isinstance(doc["ados"], dict):
            raise DreamError(f"DREAM 1.0 export needs condition RET/SHT and a 1.0 participant; "
                             f"this session has condition={doc['condition']!r}")
    return doc
