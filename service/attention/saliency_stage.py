"""The table camera's bottom-up saliency as a stage of its own, at the table state's pace.

Saliency (heatmap.saliency_map on the table depth unit's colour frame, colour contrast) changes
as slowly as the objects, so it runs in the mapping thread with objects and map, at their
period, and reaches attention with their snapshot (``ctx.saliency``). A frame is decoded only
when an update is due.
"""

from __future__ import annotations

import logging

from gazetable.core.types import FrameSet
from gazetable.service.attention.heatmap import saliency_map
from gazetable.service.stage import FrameContext, Periodic, SaliencyMap

logger = logging.getLogger(__name__)


class SaliencyStage(Periodic):
    """Stage ``saliency``: ``ctx.saliency``, the table camera's map, updated at most every ``period_s``."""

    name = "saliency"

    def __init__(self, *, sensor_id: str | None = None, period_s: float = 0.2) -> None:
        self.sensor_id = sensor_id  # default: the rig's table depth unit
        self.period_s = period_s
        self._out: SaliencyMap | None = None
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
        due = self._out is None or self.due(t, self._out.t_ref_ns)
        if due and f is not None and len(f.image_shape) == 3:  # image_shape: no decoding unless due
            self._out = SaliencyMap(saliency_map(f.image), t, f.sensor_id)
            self.computed += 1
        ctx.saliency = self._out

    def close(self) -> None:
        pass
