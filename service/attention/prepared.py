"""Map points above the table and their object labels, prepared where the map is made.

Attention filters the map to the points above the table top and labels each with the object
whose box holds it (so an object never shadows itself, visibility.py). Both change only when
the map (5 Hz) or the objects do: :class:`MapLabelsStage` runs after objects and map in the
mapping thread and fills ``ctx.map_labels``, which reaches attention with the map's snapshot.
"""

from __future__ import annotations

import numpy as np

from gazetable.core.rig import Rig
from gazetable.core.types import FrameSet, TableObject
from gazetable.service.stage import FrameContext, MapLabels

DEFAULT_TABLE_MARGIN_MM = 8.0


def boxes_key(objs: list[TableObject]) -> tuple:
    """What point labels and target saliency depend on: each target's box, kind and order."""
    return tuple((o.centroid_mm, o.extent_mm, o.kind) for o in objs)


def above_table(pts: np.ndarray, rig: Rig, *, margin_mm: float) -> np.ndarray:
    """The map points more than ``margin_mm`` above the table plane (the top is background)."""
    n_, d_ = np.asarray(rig.table_plane[:3]), float(rig.table_plane[3])
    return pts[pts @ n_ + d_ > margin_mm]


def point_labels(points_mm: np.ndarray, objs: list[TableObject], *, margin_mm: float = 10.0) -> np.ndarray:
    """Per map point: the index of the movable object whose extent box holds it, else -1.

    Fed to the occlusion test so an object never shadows its own top and sides (visibility.py)."""
    lab = np.full(points_mm.shape[0], -1, dtype=np.int64)
    for k, o in enumerate(objs):  # a few objects; each test is vectorised over the points
        if o.kind != "object":
            continue
        lo = np.asarray(o.centroid_mm) - np.asarray(o.extent_mm) / 2 - margin_mm
        hi = np.asarray(o.centroid_mm) + np.asarray(o.extent_mm) / 2 + margin_mm
        lab[np.all((points_mm >= lo) & (points_mm <= hi), axis=1) & (lab < 0)] = k
    return lab


class MapLabelsStage:
    """Stage ``map_labels``: attention's map points and labels, made again when the map or the objects change."""

    name = "map_labels"

    def __init__(self, *, table_margin_mm: float = DEFAULT_TABLE_MARGIN_MM) -> None:
        self.table_margin_mm = float(table_margin_mm)
        self._out: MapLabels | None = None
        self.prepared = 0

    def process(self, frameset: FrameSet, ctx: FrameContext) -> None:
        pts = ctx.map_points_mm
        if pts is None or not pts.size:
            return
        key = boxes_key(ctx.objects)
        out = self._out
        if out is None or out.source_mm is not pts or out.boxes_key != key:
            above = above_table(pts, ctx.rig, margin_mm=self.table_margin_mm)
            self._out = out = MapLabels(pts, above, point_labels(above, ctx.objects), key, self.table_margin_mm)
            self.prepared += 1
        ctx.map_labels = out

    def close(self) -> None:
        pass
