"""Gaze sessions: a replayable folder of GazeRays (+ skeleton) made from DREAM, and exports.

Folder layout (``gazetable.gaze_session/1``)::

    manifest.json   {"format", "created", "frames", "frame_rate", "T_table_source": {"R", "t_mm"},
                     "source": {"format": "dream", "file", "schema_errors"}, "meta": {...}}
    gaze.jsonl      one GazeRay dict per frame, in the table frame (t_ns from 0)
    skeleton.json   {joint: {"x", "y", "z", "confidence"}} in the table frame, nulls kept
"""

from __future__ import annotations

import csv
import json
import logging
import time
from dataclasses import dataclass
from datetime import datetime, timezone
from pathlib import Path
from typing import Any, Callable, Iterator, Mapping, Sequence

import numpy as np

from gazetable.core.geometry import Pose
from gazetable.core.types import AttentionEstimate, GazeRay
from gazetable.core.wire import WireError
from gazetable.drivers.dream import (JOINTS, DreamError, build_dream, dream_arrays,
                                     dream_transform, gaze_rays, load_dream, to_table, validate)

logger = logging.getLogger(__name__)

FORMAT = "gazetable.gaze_session/1"
PROGRESS_STEPS = 100  # progress calls over a whole import or export
_META_KEYS = ("date", "ados", "condition", "task", "participant")


class GazeSessionError(ValueError):
    """A gaze session folder that cannot be read; the message names the file."""


@dataclass(frozen=True, slots=True)
class GazeSession:
    """A loaded gaze session."""

    path: Path
    rays: list[GazeRay]
    skeleton: dict[str, np.ndarray]
    frame_rate: float
    T_table_source: Pose
    meta: dict[str, Any]

    def replay(self, *, realtime: bool = False, start_ns: int | None = None
               ) -> Iterator[GazeRay]:
        """The rays re-stamped to host monotonic time from ``start_ns`` (now by default);
        ``realtime`` paces them at the recorded rate."""
        t0 = time.monotonic_ns() if start_ns is None else start_ns
        for r in self.rays:
            t = t0 + r.t_ns
            if realtime:
                delay = (t - time.monotonic_ns()) / 1e9
                if delay > 0:
                    time.sleep(delay)
            yield GazeRay(t, r.origin_mm, r.direction, r.confidence, r.sensor_id, r.source,
                          r.left_direction, r.right_direction, r.head_direction,
                          r.head_yaw_deg, r.reason)


def _skel_json(skel: dict[str, np.ndarray]) -> dict[str, Any]:
    def lst(a: np.ndarray) -> list[float | None]:
        return [None if not np.isfinite(v) else float(v) for v in a.tolist()]
    return {j: {c: lst(a[:, i]) for i, c in enumerate(("x", "y", "z", "confidence"))}
            for j, a in skel.items()}


def import_dream(file: str | Path, out_dir: str | Path, *, T_table_dream: Pose | None = None,
                 schema_path: str | Path | None = None,
                 progress: Callable[[int, int], None] | None = None) -> Path:
    """Turn a DREAM file into a gaze session folder; returns the folder.

    With ``schema_path`` the file is validated first (format checking on, a tz-less date
    accepted); schema errors are refused with the file named. ``progress(done, total)`` is
    called as the rays are written.
    """
    src = Path(file)
    doc = load_dream(src)
    errors: list[str] = []
    if schema_path is not None:
        errors = validate(doc, schema_path, lenient_date=True)
        if errors:
            raise DreamError(f"{src}: not valid DREAM ({Path(schema_path).name}): "
                             + "; ".join(errors[:5]))
    T = T_table_dream if T_table_dream is not None else dream_transform()
    table = to_table(dream_arrays(doc, source=str(src)), T)
    rays = gaze_rays(table, frame_rate=float(doc["frame_rate"]))
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    with (out / "gaze.jsonl").open("w", encoding="utf-8") as f:
        every = max(1, len(rays) // PROGRESS_STEPS)
        for i, r in enumerate(rays, 1):
            f.write(json.dumps(r.to_dict(), separators=(",", ":")) + "\n")
            if progress is not None and (i % every == 0 or i == len(rays)):
                progress(i, len(rays))
    skel = {j: table[j] for j in JOINTS}
    (out / "skeleton.json").write_text(json.dumps(_skel_json(skel)), encoding="utf-8")
    manifest = {
        "format": FORMAT, "created": datetime.now(timezone.utc).isoformat(),
        "frames": len(rays), "frame_rate": float(doc["frame_rate"]),
        "T_table_source": {"R": T.R.tolist(), "t_mm": T.t.tolist()},
        "source": {"format": "dream", "file": str(src), "schema_errors": errors},
        "meta": {k: doc[k] for k in _META_KEYS if k in doc},
    }
    (out / "manifest.json").write_text(json.dumps(manifest, indent=2), encoding="utf-8")
    logger.info("imported %s: %d frames at %.2f fps into %s", src, len(rays),
                float(doc["frame_rate"]), out)
    return out


def load_gaze_session(path: str | Path) -> GazeSession:
    """Read a gaze session folder; errors name the file (and line) that is wrong."""
    p = Path(path)
    mf = p / "manifest.json"
    try:
        manifest = json.loads(mf.read_text(encoding="utf-8"))
    except (OSError, json.JSONDecodeError) as exc:
        raise GazeSessionError(f"{mf}: cannot read: {exc}") from exc
    if not isinstance(manifest, dict) or manifest.get("format") != FORMAT:
        raise GazeSessionError(f"{mf}: format is not {FORMAT!r}")
    rays = []
    gz = p / "gaze.jsonl"
    try:
        with gz.open(encoding="utf-8") as f:
            for i, line in enumerate(f, 1):
                try:
                    rays.append(GazeRay.from_dict(json.loads(line)))
                except (json.JSONDecodeError, WireError) as exc:
                    raise GazeSessionError(f"{gz}:{i}: {exc}") from exc
    except OSError as exc:
        raise GazeSessionError(f"{gz}: cannot read: {exc}") from exc
    if len(rays) != manifest.get("frames"):
        raise GazeSessionError(f"{gz}: {len(rays)} rays but manifest says {manifest.get('frames')}")
    sk = p / "skeleton.json"
    skeleton: dict[str, np.ndarray] = {}
    if sk.exists():
        raw = json.loads(sk.read_text(encoding="utf-8"))
        skeleton = {j: np.array([[np.nan if v is None else v for v in d[c]]
                                 for c in ("x", "y", "z", "confidence")], float).T
                    for j, d in raw.items()}
    T = manifest["T_table_source"]
    return GazeSession(p, rays, skeleton, float(manifest["frame_rate"]),
                       Pose(np.array(T["R"], float), np.array(T["t_mm"], float)),
                       dict(manifest.get("meta", {})))


def export_dream(rays: Sequence[GazeRay], out: str | Path, *, T_table_dream: Pose | None = None,
                 skeleton_table: dict[str, np.ndarray] | None = None,
                 meta: dict[str, Any] | None = None, frame_rate: float | None = None,
                 version: str = "1.1", schema_path: str | Path | None = None) -> Path:
    """Write a DREAM file; with ``schema_path`` it must validate (format checking on)."""
    doc = build_dream(rays, T_table_dream=T_table_dream or dream_transform(),
                      skeleton_table=skeleton_table, meta=meta, frame_rate=frame_rate,
                      version=version)  # type: ignore[arg-type]
    if schema_path is not None:
        errors = validate(doc, schema_path)
        if errors:
            raise DreamError(f"export to {out} fails {Path(schema_path).name}: "
                             + "; ".join(errors[:5]))
    path = Path(out)
    path.write_text(json.dumps(doc), encoding="utf-8")
    return path


CSV_COLUMNS = ("frame", "t_s", "origin_x_mm", "origin_y_mm", "origin_z_mm", "dir_x", "dir_y",
               "dir_z", "head_dir_x", "head_dir_y", "head_dir_z", "confidence", "sensor_id",
               "source", "map_target", "map_label", "map_probability")


def export_csv(rays: Sequence[GazeRay], out: str | Path, *,
               attention: Sequence[AttentionEstimate] = (), labels: Mapping[str, str] | None = None,
               progress: Callable[[int, int], None] | None = None) -> Path:
    """One row per gaze sample (table frame, mm); the attention MAP target (and its label, from
    ``labels``) where one has the same time stamp. Empty cells for missing values.
    ``progress(done, total)`` is called as rows are written."""
    labels = labels or {}
    every = max(1, len(rays) // PROGRESS_STEPS)
    att = {a.t_ns: a for a in attention}
    t0 = rays[0].t_ns if rays else 0
    path = Path(out)
    with path.open("w", newline="", encoding="utf-8") as f:
        w = csv.writer(f)
        w.writerow(CSV_COLUMNS)
        for i, r in enumerate(rays):
            a = att.get(r.t_ns)
            vals = [*r.origin_mm, *r.direction, *(r.head_direction or (None,) * 3)]
            w.writerow([i, f"{(r.t_ns - t0) / 1e9:.6f}",
                        *["" if v is None or not np.isfinite(v) else f"{v:.6g}" for v in vals],
                        f"{r.confidence:.4g}", r.sensor_id, r.source,
                        a.map_target if a else "", labels.get(a.map_target, a.map_target) if a else "",
                        f"{a.map_probability:.4g}" if a else ""])
            if progress is not None and ((i + 1) % every == 0 or i + 1 == len(rays)):
                progress(i + 1, len(rays))
    return path
