"""What the daemon's mapping thread hands the analysis thread, and the start-up heap freeze.

The mapping stages (objects, map, saliency, map labels: pipeline_spec.py) run in
``stage-mapping`` on the newest context the analysis thread offers; they publish an immutable
:class:`MapSnapshot` of the fields they wrote, which the analysis thread gives each later
context (:func:`apply_snapshot`) before the first stage that reads one of them, so their bursts
never hold up the 30 Hz gaze path.
"""

from __future__ import annotations

import gc
import logging
import time
from collections.abc import Sequence
from dataclasses import dataclass, replace

import numpy as np

from gazetable.core.rig import Rig
from gazetable.core.types import TableObject, vec3
from gazetable.service.stage import FrameContext, MapLabels, SaliencyMap

logger = logging.getLogger(__name__)

# the FrameContext fields a snapshot carries: what stages of the mapping thread may write
MAPPED_FIELDS = ("objects", "map_points_mm", "saliency", "map_labels")


def static_targets(rig: Rig, t_ns: int) -> list[TableObject]:
    """The rig's robot head, therapist and named areas as TableObjects."""
    out = []
    for t in rig.targets.values():
        ext = np.asarray(t.size_mm, dtype=float)
        out.append(TableObject(t.target_id, t.label or t.target_id, vec3(t.position_mm), vec3(ext), (0.0, 0.0),
                               float(np.linalg.norm(ext)), t_ns, t.kind if t.kind != "object" else "area"))
    return out


@dataclass(frozen=True, slots=True)
class MapSnapshot:
    """What the mapping thread published last, as of the FrameSet at ``t_ref_ns``."""

    t_ref_ns: int
    objects: tuple[TableObject, ...]
    map_points_mm: np.ndarray | None
    published_ns: int  # time.monotonic_ns()
    saliency: SaliencyMap | None = None
    map_labels: MapLabels | None = None

    @classmethod
    def of(cls, ctx: FrameContext) -> "MapSnapshot":
        """The mapped fields of a context the mapping stages filled."""
        return cls(t_ref_ns=ctx.frameset.t_ref_ns, objects=tuple(ctx.objects), map_points_mm=ctx.map_points_mm,
                   published_ns=time.monotonic_ns(), saliency=ctx.saliency, map_labels=ctx.map_labels)


def apply_snapshot(ctx: FrameContext, snap: MapSnapshot | None, *, table_depth_ids: Sequence[str]) -> None:
    """Give ``ctx`` the snapshot's fields and their age (``map_age_ms``); before the first snapshot,
    the rig's static targets as its objects."""
    t = ctx.frameset.t_ref_ns
    if snap is None:
        ctx.objects = static_targets(ctx.rig, t)
        return
    # The tracker's verdict lags by the mapping thread's delay; a FrameSet without the table's
    # depth frame (unit lost) makes every object not seen in it stale at once, as in line.
    if any(sid not in ctx.frameset.frames for sid in table_depth_ids):
        ctx.objects = [replace(o, stale=True) if o.kind == "object" and o.last_seen_ns < t else o
                       for o in snap.objects]
    else:
        ctx.objects = list(snap.objects)
    ctx.map_points_mm = snap.map_points_mm
    ctx.saliency = snap.saliency
    ctx.map_labels = snap.map_labels
    ctx.map_age_ms = (t - snap.t_ref_ns) / 1e6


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
