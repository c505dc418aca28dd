"""The table camera's bottom-up saliency as a stage of its own, at the table state's pace.

Saliency (heatmap.saliency_map on the table depth unit's colour frame: colour contrast since
2026-12-14, ~1.5 ms CPU at 640x400 plus the frame's decoding; the spectral residual it replaced
took ~3.5 ms, ~8-11 ms with decoding) changes as slowly as the objects. Computed inside the attention stage it was
that stage's 5 Hz tail (p95 18 ms against 5 ms at the median, bench/end_to_end.py's per-stage
breakdown); as a stage it runs in the daemon's mapping thread with objects and map, and
attention reads the newest map it published (``ctx.extras["saliency_map"]``: (map, FrameSet
time)). Without the mapping thread it simply runs before attention.
"""

from __future__ import annotations

import logging

import numpy as np

from gazetable.core.types import FrameSet
from gazetable.service.attention.heatmap import saliency_map
from gazetable.service.stage import FrameContext

logger = logging.getLogger(__name__)


class SaliencyStage:
    """Stage ``saliency``: ``ctx.extras["saliency_map"]`` = (H x W float32 in [0, 1], t_ref_ns)."""

    name = "saliency"

    def __init__(self, *, sensor_id: str | None = None, period_s: float = 0.2) -> None:
        self.sensor_id = sensor_id  # default: the rig's table depth unit
        self.period_ns = int(period_s * 1e9)
        self._map: np.ndarray | None = None
        self._t_ns = 0
        self.computed = 0

    def _sensor(self, ctx: FrameContext) -> str | None:
        if self.sensor_id is not None:
            return self.sensor_id
        table = ctx.rig.by_role("table_depth")
        return table[0].sensor_id if table else None

    def process(self, frameset: FrameSet, ctx: FrameContext) -> None:
        sid = self._sensor(ctx)
        f = frameset.frames.get(sid) if sid is not None else None
        t = frameset.t_ref_ns
        due = self._map is None or not 0 <= t - self._t_ns < self.period_ns
        if due and f is not None and len(f.image_shape) == 3:  # image_shape: no decoding unless due
            self._map, self._t_ns = saliency_map(f.image), t
            self.computed += 1
        if self._map is not None:
            ctx.extras["saliency_map"] = (self._map, self._t_ns)

    def close(self) -> None:
        pass
