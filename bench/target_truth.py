"""Ground truth of a pre-rendered twin session for scoring what the child looks at.

Per scene frame: what the child looks at (an object id, ``robot``, ``therapist`` or
``elsewhere``; saccades count as elsewhere), the head pose, the gaze, the robot's head and the
therapist's; per sensor the frame stamps, so a published message's ``t_ns`` (a FrameSet's
reference time: one sensor's frame stamp, shifted by the replay onto the host clock) finds its
frame exactly. From those: eye-contact bouts, near-misses (looks 2.5-20 deg from a face centre)
and the joint-attention truth of every scripted cue (the first frame on the cued target within
the window, and its latency).
"""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

FACES = ("robot", "therapist")
NEAR_BANDS = ((5, 2.5, 7.5), (10, 7.5, 12.5), (15, 12.5, 20.0))  # band, from, to (deg from a face centre)
JA_WINDOW_S = 5.0  # as the episode tracker's window
MIN_BOUT_S = 0.2  # as the episode tracker's minimum dwell


@dataclass(frozen=True, slots=True)
class Interval:
    target: str
    start_s: float
    end_s: float
    band: int = 0  # near-misses: 5, 10 or 15 deg

    @property
    def duration_s(self) -> float:
        return self.end_s - self.start_s


@dataclass(frozen=True, slots=True)
class CueTruth:
    cue_id: str
    t_s: float
    who: str
    target: str
    success: bool
    latency_s: float | None


@dataclass(slots=True)
class SessionTruth:
    """Everything the scorer needs from one rendered session (arrays indexed by scene frame)."""

    path: Path
    scenario: str
    seed: int
    identity: str
    depth_gain: float
    fps: float
    t_s: np.ndarray                      # (N,)
    looked_at: list[str]
    present: np.ndarray                  # (N,) bool
    head_R: np.ndarray                   # (N, 3, 3), NaN when away
    fixation_mm: np.ndarray              # (N, 3), NaN in saccades / when away
    origin_mm: np.ndarray                # (N, 3)
    gaze_dir: np.ndarray                 # (N, 3) the true gaze ray's direction (visual axes), NaN when away
    robot_mm: np.ndarray                 # (N, 3)
    robot_R: np.ndarray                  # (N, 3, 3)
    therapist_mm: np.ndarray             # (N, 3)
    objects: list[dict[str, Any]]        # per frame {id: centre_mm}
    stamps_ns: dict[str, np.ndarray]     # per sensor, recorded t_ns of frame k
    t0_ns: int                           # the session's first stamp (the replay maps it to its start)
    object_ids: tuple[str, ...]
    cues: list[CueTruth] = field(default_factory=list)

    @property
    def classes(self) -> list[str]:
        return [*self.object_ids, *FACES, "elsewhere"]


def _arr(v: Any, n: int) -> np.ndarray:
    return np.full(n, np.nan) if v is None else np.asarray(v, dtype=np.float64)


def load_truth(session: Path, *, scenario_events: list[Any] | None = None) -> SessionTruth:
    """The truth of ``session`` (a pre-rendered twin session); ``scenario_events`` its scenario's
    events (cues give the joint-attention truth)."""
    manifest = json.loads((session / "manifest.json").read_text(encoding="utf-8"))
    meta = manifest.get("meta", {})
    stamps: dict[str, np.ndarray] = {}
    common: list[dict[str, Any]] = []
    for st in manifest["streams"]:
        rows = [json.loads(line) for line in (session / st["frames"]).read_text(encoding="utf-8").splitlines() if line]
        stamps[st["sensor_id"]] = np.array([r["t_ns"] for r in rows], np.int64)
        if not common:
            common = [r["truth"] for r in rows]
    n = len(common)
    nan3 = np.full(3, np.nan)
    head_R = np.stack([_arr(t["head"]["R"], 9).reshape(3, 3) if t.get("head") else np.full((3, 3), np.nan)
                       for t in common])
    fix = np.stack([_arr((t.get("gaze") or {}).get("fixation_point_mm") if not t.get("in_saccade") else None, 3)
                    for t in common])
    origin = np.stack([_arr((t.get("gaze") or {}).get("origin_mm"), 3) for t in common])
    gdir = np.stack([_arr((t.get("gaze") or {}).get("direction"), 3) for t in common])
    robot = np.stack([_arr((t.get("robot") or {}).get("position_mm"), 3) for t in common])
    robot_R = np.stack([_arr((t.get("robot") or {}).get("R"), 9).reshape(3, 3) for t in common])
    ther = np.stack([_arr(t.get("therapist_mm"), 3) if t.get("therapist_mm") is not None else nan3 for t in common])
    objects = [{k: np.asarray(v["centre_mm"], dtype=np.float64) for k, v in (t.get("objects") or {}).items()}
               for t in common]
    truth = SessionTruth(session, str(meta.get("scenario", "")), int(meta.get("seed", 0)),
                         str(meta.get("identity", "")), float(meta.get("depth_gain", 0.0)), float(meta.get("fps", 30.0)),
                         np.array([t["t_s"] for t in common]), [t["looked_at"] for t in common],
                         np.array([bool(t["present"]) for t in common]), head_R, fix, origin, gdir, robot, robot_R, ther,
                         objects, stamps, int(min(int(v[0]) for v in stamps.values() if len(v))),
                         tuple(objects[0]) if objects else ())
    truth.cues = cue_truth(truth, scenario_events or [])
    return truth


def cue_truth(truth: SessionTruth, events: list[Any]) -> list[CueTruth]:
    """Per scripted cue: success = a frame on the cued target within the window; latency to the first."""
    out = []
    for e in events:
        if e.kind != "cue" or e.t_s + JA_WINDOW_S > truth.t_s[-1] + 1e-9:
            continue
        inside = np.flatnonzero((truth.t_s >= e.t_s) & (truth.t_s <= e.t_s + JA_WINDOW_S))
        hit = [k for k in inside if truth.looked_at[k] == e.target]
        out.append(CueTruth(f"script-{e.t_s:g}", float(e.t_s), e.who, e.target, bool(hit),
                            float(truth.t_s[hit[0]] - e.t_s) if hit else None))
    return out


def runs(labels: list[str], t_s: np.ndarray, dt_s: float) -> list[Interval]:
    """Maximal runs of one label as intervals [first frame, last frame + one period)."""
    out: list[Interval] = []
    start = 0
    for k in range(1, len(labels) + 1):
        if k == len(labels) or labels[k] != labels[start]:
            out.append(Interval(labels[start], float(t_s[start]), float(t_s[k - 1] + dt_s)))
            start = k
    return out


def eye_contact_bouts(truth: SessionTruth) -> list[Interval]:
    """True eye-contact bouts: runs on the robot or the therapist of at least ``MIN_BOUT_S``."""
    return [r for r in runs(truth.looked_at, truth.t_s, 1.0 / truth.fps)
            if r.target in FACES and r.duration_s >= MIN_BOUT_S]


def face_offsets_deg(truth: SessionTruth) -> tuple[np.ndarray, list[str]]:
    """Per frame the angle (deg) between the look and the nearest face centre, and that face."""
    n = len(truth.t_s)
    best, which = np.full(n, np.inf), ["" for _ in range(n)]
    d = truth.fixation_mm - truth.origin_mm
    for face, centre in (("robot", truth.robot_mm), ("therapist", truth.therapist_mm)):
        to = centre - truth.origin_mm
        cos = np.sum(d * to, axis=1) / np.maximum(np.linalg.norm(d, axis=1) * np.linalg.norm(to, axis=1), 1e-9)
        ang = np.degrees(np.arccos(np.clip(cos, -1.0, 1.0)))
        ang = np.where(np.isfinite(ang), ang, np.inf)
        for k in np.flatnonzero(ang < best):
            which[k] = face
        best = np.minimum(best, ang)
    return best, which


def near_misses(truth: SessionTruth) -> list[Interval]:
    """Looks beside a face (not on it): runs of one band and face, at least ``MIN_BOUT_S`` long."""
    ang, face = face_offsets_deg(truth)
    labels = []
    for k, a in enumerate(ang):
        band = next((b for b, lo, hi in NEAR_BANDS if lo <= a < hi), 0)
        labels.append(f"{face[k]}:{band}" if band and truth.looked_at[k] not in FACES else "")
    return [Interval(r.target.split(":")[0], r.start_s, r.end_s, int(r.target.split(":")[1]))
            for r in runs(labels, truth.t_s, 1.0 / truth.fps) if r.target and r.duration_s >= MIN_BOUT_S]


def camera_yaw_deg(truth: SessionTruth, k: int, T_table_cam: Any) -> float:
    """Frame ``k``'s camera-relative yaw (bench/perception_twin.py camera_relative_yaw_deg)."""
    from bench.perception_twin import camera_relative_yaw_deg

    return camera_relative_yaw_deg(truth.head_R[k], T_table_cam)
