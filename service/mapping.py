"""What the daemon's mapping thread hands the analysis thread, and the start-up heap freeze.

The 5 Hz objects and map stages run in ``stage-mapping`` on the newest context the analysis
thread offers; they publish an immutable :class:`MapSnapshot` that attention then reads
(:func:`apply_snapshot`), so their bursts never hold up the 30 Hz gaze path.
"""

from __future__ import annotations

import gc
import logging
import time
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field, replace
from typing import Any

import numpy as np

from gazetable.core.types import TableObject
from gazetable.service.stage import FrameContext

logger = logging.getLogger(__name__)

# ctx.extras the mapping stages fill that travel to attention with the snapshot
PUBLISHED_EXTRAS = ("saliency_map", "map_labels")


@dataclass(frozen=True, slots=True)
class MapSnapshot:
    """What the mapping thread published last: objects and map points as of ``t_ref_ns``."""

    t_ref_ns: int
    objects: tuple[TableObject, ...]
    map_points_mm: np.ndarray | None
    published_ns: int  # time.monotonic_ns()
    # what else the mapping stages prepared for attention (PUBLISHED_EXTRAS: saliency, map labels)
    extras: Mapping[str, Any] = field(default_factory=dict)


def apply_snapshot(ctx: FrameContext, snap: MapSnapshot, *, table_depth_ids: Sequence[str]) -> None:
    """Give ``ctx`` the snapshot's objects and map points (and their age, ``map_age_ms``)."""
    t = ctx.frameset.t_ref_ns
    # The tracker's verdict lags by the mapping thread's delay; a FrameSet without the table's
    # depth frame (unit lost) makes every object not seen in it stale at once, as in line.
    if any(sid not in ctx.frameset.frames for sid in table_depth_ids):
        ctx.objects = [replace(o, stale=True) if o.kind == "object" and o.last_seen_ns < t else o
                       for o in snap.objects]
    else:
        ctx.objects = list(snap.objects)
    if snap.map_points_mm is not None:
        ctx.extras["map_points_mm"] = snap.map_points_mm
    ctx.extras.update(snap.extras)
    ctx.extras["map_age_ms"] = (t - snap.t_ref_ns) / 1e6


def freeze_heap(when: str, *, generation: int = 2) -> None:
    """Collect garbage, then move every object still alive out of the cyclic GC's generations.

    Frozen objects are still freed by reference counting; only cycles among them would stay,
    and the collection just before leaves none that are garbage now (``generation`` < 2: only
    the young generations are collected first, ~0.65 s less on a running pipeline; older cyclic
    garbage, if any, then stays for good)."""
    t0 = time.monotonic()
    gc.collect(generation)
    gc.freeze()
    logger.info("heap frozen at %s: %d objects out of the GC's scans (%.0f ms)", when, gc.get_freeze_count(),
                1e3 * (time.monotonic() - t0))
