"""The robot's head pose from the bus, as the attention stage's robot target.

A robot publishes its head pose on ``gazetable/<table>/robot/pose`` (``RobotPose``: position
and orientation in the table frame, its base registered through the rig's robot target, its
own time stamp and the latency it declares). :class:`RobotPoseInput` keeps the newest good
pose per target and moves that target's centre to it; when none arrived for ``fresh_s`` (1 s)
the rig's point is used again and, once a robot has sent poses, the target is flagged
``stale``. Attention uses the head's position; the orientation is carried for clients.

Bad poses never raise: malformed ones (non-finite numbers, not a unit quaternion, a declared
latency outside 0..``max_latency_ms``, an unknown target, farther than ``max_move_mm`` from the
rig's point) and stale ones (not newer, on the robot's own clock, than the last one taken) are
counted and ignored, the first of each kind logged.
"""

from __future__ import annotations

import logging
import math
import threading
import time
from collections import Counter
from collections.abc import Callable, Mapping, Sequence
from dataclasses import replace

import numpy as np

from gazetable.core.rig import Rig
from gazetable.core.types import RobotPose, TableObject, vec3

logger = logging.getLogger(__name__)

FRESH_S = 1.0


class RobotPoseInput:
    """Thread-safe: :meth:`put` runs on Zenoh's thread, :meth:`apply` on the analysis thread."""

    def __init__(self, rig_points_mm: Mapping[str, Sequence[float]], *, fresh_s: float = FRESH_S,
                 max_latency_ms: float = 1000.0, max_move_mm: float = 800.0,
                 clock: Callable[[], int] = time.monotonic_ns) -> None:
        self.rig_points_mm = {k: np.asarray(v, dtype=np.float64) for k, v in rig_points_mm.items()}
        self.fresh_ns = int(fresh_s * 1e9)
        self.max_latency_ms = float(max_latency_ms)
        self.max_move_mm = float(max_move_mm)
        self._clock = clock
        self._lock = threading.Lock()
        self._newest: dict[str, tuple[RobotPose, int]] = {}  # target -> (pose, host arrival ns)
        self._counts: Counter[str] = Counter()

    @staticmethod
    def from_rig(rig: Rig, **kw: float) -> "RobotPoseInput":
        """An input for the rig's robot targets (their points are the fallback and the registration)."""
        return RobotPoseInput({t.target_id: t.position_mm for t in rig.targets.values() if t.kind == "robot"}, **kw)

    def _problem(self, pose: RobotPose) -> str | None:
        p, q = np.asarray(pose.position_mm, dtype=np.float64), np.asarray(pose.orientation_wxyz, dtype=np.float64)
        rest = self.rig_points_mm.get(pose.target_id)
        if rest is None:
            return f"unknown target {pose.target_id!r} (robot targets {sorted(self.rig_points_mm)})"
        if not (np.all(np.isfinite(p)) and np.all(np.isfinite(q)) and math.isfinite(pose.latency_ms)):
            return "non-finite position, orientation or latency"
        if abs(float(np.linalg.norm(q)) - 1.0) > 0.05:
            return f"orientation_wxyz is not a unit quaternion (norm {float(np.linalg.norm(q)):.3f})"
        if not 0.0 <= pose.latency_ms <= self.max_latency_ms:
            return f"latency_ms {pose.latency_ms} outside 0..{self.max_latency_ms:g}"
        moved = float(np.linalg.norm(p - rest))
        if moved > self.max_move_mm:
            return f"{moved:.0f} mm from the rig's point (more than {self.max_move_mm:g})"
        return None

    def _count(self, kind: str, detail: str = "") -> None:
        self._counts[kind] += 1
        if detail and self._counts[kind] == 1:
            logger.warning("robot pose ignored (%s): %s; further ones are only counted", kind, detail)

    def put(self, pose: RobotPose) -> None:
        """Take a pose from the bus (any thread); bad or stale ones are counted, not taken."""
        now = self._clock()
        with self._lock:
            problem = self._problem(pose)
            if problem is not None:
                self._count("malformed", problem)
                return
            last = self._newest.get(pose.target_id)
            if last is not None and pose.t_ns <= last[0].t_ns:
                self._count("stale", f"t_ns {pose.t_ns} not after the last pose's {last[0].t_ns}")
                return
            self._newest[pose.target_id] = (pose, now)
            self._count("ok")

    def apply(self, objects: Sequence[TableObject]) -> list[TableObject]:
        """``objects`` with each robot target at its fresh pose, or at the rig's point (flagged
        ``stale`` once a pose had come)."""
        now = self._clock()
        out = []
        with self._lock:
            for o in objects:
                got = self._newest.get(o.object_id) if o.kind == "robot" else None
                if got is None:
                    out.append(o)
                elif now - got[1] <= self.fresh_ns:
                    out.append(replace(o, centroid_mm=vec3(got[0].position_mm), stale=False))
                    self._counts["frames_posed"] += 1
                else:
                    out.append(replace(o, stale=True))
                    self._counts["frames_fallback"] += 1
        return out

    def stats(self) -> dict[str, int]:
        """Poses taken (``ok``), ``malformed``, ``stale``; frames with the pose and with the fallback."""
        with self._lock:
            out = dict(self._counts)
        for k in ("ok", "malformed", "stale", "frames_posed", "frames_fallback"):
            out.setdefault(k, 0)
        return out
