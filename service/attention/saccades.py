"""Saccades: while the gaze is in flight between two targets the child looks at none of them.

A velocity threshold (I-VT, Salvucci and Goldberg 2000) on the published rays: when the ray's
direction turned faster than ``threshold_deg_s`` since the previous FrameSet's, attention says
``elsewhere`` for that FrameSet. Fixations, the slow drift of a held toy or a turning robot's
head, blinks (the ray is held) and head turns with the eyes on the target stay well below it;
a saccade between targets 20-45 deg apart lasts 2-4 frames at 30 fps and turns the ray by 5-15
deg a frame. Without this the frames in flight were decided for whatever target the ray
passed (the twin's truth, and the child, look at nothing then).
"""

from __future__ import annotations

import numpy as np

from gazetable.core.types import GazeRay

THRESHOLD_DEG_S = 100.0
MAX_GAP_S = 0.2  # rays further apart than this are not compared (a lost face, a gap)


class SaccadeGate:
    """Whether each new ray is mid-saccade (one instance per stream of rays, not thread-safe)."""

    def __init__(self, *, threshold_deg_s: float = THRESHOLD_DEG_S, max_gap_s: float = MAX_GAP_S) -> None:
        if threshold_deg_s <= 0:
            raise ValueError(f"saccade threshold must be > 0 deg/s, got {threshold_deg_s}")
        self.threshold_deg_s = float(threshold_deg_s)
        self.max_gap_ns = int(max_gap_s * 1e9)
        self._last: tuple[int, np.ndarray] | None = None

    def in_saccade(self, ray: GazeRay | None) -> bool:
        """True when ``ray`` turned faster than the threshold since the previous measured ray."""
        if ray is None or ray.source != "face":
            if ray is None or ray.source == "none":
                self._last = None
            return False
        d = np.asarray(ray.direction, dtype=np.float64)
        n = float(np.linalg.norm(d))
        if not np.isfinite(n) or n < 1e-9:
            return False
        d = d / n
        last, self._last = self._last, (ray.t_ns, d)
        if last is None or not 0 < ray.t_ns - last[0] <= self.max_gap_ns:
            return False
        turn = float(np.degrees(np.arccos(np.clip(float(d @ last[1]), -1.0, 1.0))))
        return turn / ((ray.t_ns - last[0]) / 1e9) > self.threshold_deg_s
