"""Pre-rendered twin sessions with ground truth for the perception benchmarks.

Each (scenario, seed, fps, seconds) is rendered once with the twin's ``render_session`` into a
cache folder and replayed with ``ReplayDevice`` as fast as it decodes; frames are regrouped
into FrameSets by their frame number (the twin stamps each sensor with its own latency).
Stages get the FrameSet without truth; the benchmark keeps the truth beside it.
"""

from __future__ import annotations

import os

os.environ.setdefault("DEPTHAI_PROTOCOL", "usb")
os.environ.setdefault("DEPTHAI_TELEMETRY", "0")

import logging  # noqa: E402
import shutil  # noqa: E402
import time  # noqa: E402
from pathlib import Path  # noqa: E402
from typing import Any, Iterator  # noqa: E402

import numpy as np  # noqa: E402

from gazetable.core.models import default_data_dir  # noqa: E402
from gazetable.core.rig import Rig  # noqa: E402
from gazetable.core.types import Frame, FrameSet  # noqa: E402

logger = logging.getLogger(__name__)

FACE_CAMS = ("face_right", "face_centre", "face_left")
SENSORS = FACE_CAMS + ("oak_child",)


def cache_dir() -> Path:
    return default_data_dir() / "bench_cache"


def ensure_session(scenario: str, *, rig: Rig, seed: int, fps: float, seconds: float | None,
                   root: Path | None = None, sensors: tuple[str, ...] = SENSORS, identity: str | None = None,
                   depth_gain: float | None = None) -> Path:
    """The session folder of this render, rendering it (without id buffers) when not cached.

    ``identity`` / ``depth_gain``: the child's face and its relief (drivers/twin/head.py); other
    than the tuning face at the default relief they are part of the folder's name."""
    from gazetable.core.progress import Progress
    from gazetable.drivers.twin.head import DEPTH_GAIN, TUNING_IDENTITY
    from gazetable.drivers.twin.session import render_session

    name = f"{Path(scenario).stem}_s{seed}_f{fps:g}_d{seconds if seconds is not None else 'all'}_{len(sensors)}"
    if (identity or TUNING_IDENTITY) != TUNING_IDENTITY or (depth_gain is not None and depth_gain != DEPTH_GAIN):
        name += f"_{identity or TUNING_IDENTITY}_relief{depth_gain if depth_gain is not None else DEPTH_GAIN:g}"
    out = (root or cache_dir()) / name
    if (out / "manifest.json").is_file() and (out / ".complete").is_file():
        return out
    tmp = out.with_name(f".{out.name}.partial")  # rendered beside, renamed: never half-written
    shutil.rmtree(tmp, ignore_errors=True)
    out.parent.mkdir(parents=True, exist_ok=True)
    t0 = time.perf_counter()
    with Progress(f"rendering twin cache {name}", log=logger) as bar:
        render_session(scenario, tmp, rig=rig, seed=seed, fps=fps, seconds=seconds, with_ids=False,
                       sensor_ids=list(sensors), identity=identity, depth_gain=depth_gain, progress=bar.update)
    (tmp / ".complete").write_text("ok\n")
    shutil.rmtree(out, ignore_errors=True)
    tmp.rename(out)
    logger.info("rendered %s in %.1f s", out, time.perf_counter() - t0)
    return out


def framesets(session: Path, *, sensors: tuple[str, ...] = SENSORS
              ) -> Iterator[tuple[FrameSet, dict[str, Any]]]:
    """(FrameSet without truth, truth by sensor) in frame order, streaming (bounded memory)."""
    from gazetable.drivers.replay import ReplayDevice
    from gazetable.drivers.session_format import EndOfStream

    dev = ReplayDevice(session, realtime=False)
    dev.open()
    pending: dict[int, dict[str, Frame]] = {}

    def emit(seq: int) -> tuple[FrameSet, dict[str, Any]]:
        frames = pending.pop(seq)
        t_ref = min(f.t_ns for f in frames.values())
        fs = FrameSet(seq, t_ref, frames, tuple(s for s in sensors if s not in frames))
        return fs.without_truth(), {s: f.truth for s, f in frames.items()}

    try:
        while True:
            try:
                got = dev.read(timeout_s=1.0)
            except EndOfStream:
                break
            for f in got:
                if f.sensor_id in sensors:
                    pending.setdefault(f.seq, {})[f.sensor_id] = f
            done = [s for s, fr in pending.items() if len(fr) == len(sensors)]
            stale = [s for s in pending if pending and s < max(pending) - 2 and s not in done]
            for s in sorted(done + stale):
                yield emit(s)
        for s in sorted(pending):
            yield emit(s)
    finally:
        dev.close()


def common(truth: dict[str, Any]) -> dict[str, Any]:
    """Any one sensor's truth (the sensor-independent keys are the same in all)."""
    return next(iter(truth.values()))


def gaze_truth(truth: dict[str, Any]) -> tuple[np.ndarray, np.ndarray] | None:
    """(origin, direction) of the true gaze ray (visual axis), or None when the child is away."""
    g = common(truth).get("gaze")
    if not g:
        return None
    return np.asarray(g["origin_mm"], dtype=float), np.asarray(g["direction"], dtype=float)


CAMERA_YAW_BINS_DEG = ((0, 10), (10, 20), (20, 30), (30, 45), (45, 90))


def camera_relative_yaw_deg(head_R_table: np.ndarray, T_table_cam: Any) -> float:
    """The angle between the head's forward axis and the direction back along the camera's optical
    axis (0 = facing that camera), degrees: the yaw the camera the selector used sees."""
    fwd = np.asarray(head_R_table, dtype=float)[:, 0]
    back = -np.asarray(T_table_cam.R)[:, 2]
    return float(np.degrees(np.arccos(np.clip(float(fwd @ back), -1.0, 1.0))))


def camera_yaw_bin(yaw_deg: float) -> str:
    return next((f"{lo}-{hi}" for lo, hi in CAMERA_YAW_BINS_DEG if lo <= yaw_deg < hi), "90+")


def camera_yaw_deg(truth: dict[str, Any], T_table_cam: Any) -> float | None:
    """:func:`camera_relative_yaw_deg` of a frame's truth, or None when the child is away."""
    h = common(truth).get("head")
    return None if not h else camera_relative_yaw_deg(np.asarray(h["R"], dtype=float), T_table_cam)


def head_yaw_deg(truth: dict[str, Any]) -> float | None:
    """Head yaw from the child's forward axis (table +x), degrees, or None when away."""
    h = common(truth).get("head")
    if not h:
        return None
    R = np.asarray(h["R"], dtype=float)
    return float(np.degrees(np.arctan2(R[1, 0], R[0, 0])))


def fixation_ids(truths: list[dict[str, Any]], *, fps: float, min_ms: float = 200.0,
                 same_deg: float = 1.0) -> np.ndarray:
    """A fixation number per frame (-1 in saccades/blinks/away): runs where the direction from the
    eye to the fixation point stays within ``same_deg`` of the run's first frame, lasting at least
    ``min_ms``. (A tolerance, not equal points: with head sway the point moves by a fraction of a
    millimetre every frame, which at 10 fps left the yaw sweep without any fixation.)"""
    dirs: list[np.ndarray | None] = []
    for t in truths:
        c = common(t)
        g = c.get("gaze")
        if not g or c.get("in_saccade") or g.get("fixation_point_mm") is None or float(c.get("blink") or 0) > 0.2:
            dirs.append(None)
            continue
        d = np.asarray(g["fixation_point_mm"], dtype=float) - np.asarray(g["origin_mm"], dtype=float)
        n = float(np.linalg.norm(d))
        dirs.append(d / n if n > 0 else None)
    cos_same = float(np.cos(np.radians(same_deg)))
    ids = np.full(len(dirs), -1)
    k, start, n = 0, 0, len(dirs)
    while start < n:
        end = start
        if dirs[start] is not None:
            while end + 1 < n and dirs[end + 1] is not None and float(dirs[end + 1] @ dirs[start]) >= cos_same:
                end += 1
        if dirs[start] is not None and (end - start + 1) * 1000.0 / fps >= min_ms:
            ids[start:end + 1] = k
            k += 1
        start = end + 1
    return ids
