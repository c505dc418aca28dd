"""Stable object ids across frames, default labels, therapist labels (issue 5 item 1).

Association is by position and appearance (Hungarian assignment on a cost that mixes centroid
distance and UV colour distance). A track that is not seen is kept for ``keep_s`` (an occluded
object, or one picked up and put back nearby) and marked stale meanwhile; a lost object that
comes back with the same appearance near its old place gets its old id back.

The tracker is the one source of object labels (dashboard, report, API, exports and the bus
all show what it reports): a track's default label is the one its segmentations gave most
often (so it does not flicker between "ball" and "box"), a therapist's label replaces it, and
labels are unique per table: two objects with one description become "blue ball (left)" and
"blue ball (right)" (the child's left, +y), kept while the same objects share it.
"""

from __future__ import annotations

import logging
from collections import Counter
from dataclasses import dataclass, field, replace

import cv2
import numpy as np
from scipy.optimize import linear_sum_assignment

from gazetable.core.types import TableObject, vec3
from gazetable.service.attention.table import Blob

logger = logging.getLogger(__name__)

# Top-view fill of the bounding box above which a blob is a box: a disk fills 0.785, and a small
# cube's outline, eroded by the depth unit's edges, fills 0.86-1.0 (tests/unit/test_attention_objects.py).
BOX_FILL = 0.85
MAX_SIDE_GROUPS = 256  # remembered side-word assignments (groups of objects sharing a label)

def colour_name(mean_uv: tuple[float, float], mean_bgr: tuple[float, float, float] | None = None) -> str:
    """A plain colour word from mean BGR (preferred) or UV chroma."""
    if mean_bgr is not None:
        px = np.uint8([[list(np.clip(mean_bgr, 0, 255))]])
        hh, s, v = cv2.cvtColor(px, cv2.COLOR_BGR2HSV)[0, 0].astype(float)
        if v < 50:
            return "black"
        if s < 50:
            return "white" if v > 180 else "grey"
        hue = hh * 2.0
        for limit, name in ((15, "red"), (40, "orange"), (70, "yellow"), (165, "green"), (195, "cyan"),
                            (260, "blue"), (300, "purple"), (340, "pink"), (361, "red")):
            if hue < limit:
                return name
    u, v = mean_uv  # back to RGB at mid luma, then the same HSV naming
    y = 0.5
    r, b = y + v / 0.877, y + u / 0.492
    g = (y - 0.299 * r - 0.114 * b) / 0.587
    return colour_name(mean_uv, tuple(float(np.clip(x * 255, 0, 255)) for x in (b, g, r)))


def default_label(blob: Blob) -> str:
    """'small red box' from colour, size and shape."""
    big = float(np.max(blob.extent_mm))
    size = "small" if big < 80 else ("large" if big > 150 else "")
    foot = blob.extent_mm[:2]
    if blob.fill > BOX_FILL:
        shape = "box"
    elif blob.height_mm > 1.3 * float(foot.max()):
        shape = "cylinder"
    elif abs(blob.height_mm - float(foot.mean())) < 0.25 * float(foot.mean()):
        shape = "ball"
    else:
        shape = "round object" if blob.fill < 0.85 else "box"
    words = [w for w in (size, colour_name(blob.mean_uv, blob.mean_bgr), shape) if w]
    return " ".join(words)


@dataclass(slots=True)
class _Track:
    object_id: str
    blob: Blob
    last_seen_ns: int
    hits: int = 1
    label: str = ""  # the most voted default label so far (every segmentation of the track votes)
    votes: Counter[str] = field(default_factory=Counter)

    def vote(self) -> None:
        self.votes[default_label(self.blob)] += 1
        self.label = self.votes.most_common(1)[0][0]  # ties: the label seen first
    history_uv: list[tuple[float, float]] = field(default_factory=list)


class ObjectTracker:
    """Keeps object ids stable; therapist labels (``set_label``) override the default labels."""

    def __init__(self, *, max_dist_mm: float = 120.0, uv_weight_mm: float = 600.0, keep_s: float = 30.0,
                 min_hits: int = 2) -> None:
        self.max_dist_mm = max_dist_mm
        self.uv_weight_mm = uv_weight_mm
        self.keep_ns = int(keep_s * 1e9)
        self.min_hits = min_hits
        self._tracks: dict[str, _Track] = {}
        self._labels: dict[str, str] = {}
        self._sides: dict[tuple[str, tuple[str, ...]], dict[str, str]] = {}
        self._next = 1

    def set_label(self, object_id: str, label: str) -> None:
        """A therapist's label; kept for the id even while the object is away."""
        if not label.strip():
            raise ValueError(f"object {object_id!r}: empty label")
        self._labels[object_id] = label.strip()

    def _cost(self, blobs: list[Blob], tracks: list[_Track]) -> np.ndarray:
        bc = np.array([b.centroid_mm[:2] for b in blobs]).reshape(-1, 2)
        tc = np.array([t.blob.centroid_mm[:2] for t in tracks]).reshape(-1, 2)
        bu = np.array([b.mean_uv for b in blobs]).reshape(-1, 2)
        tu = np.array([t.blob.mean_uv for t in tracks]).reshape(-1, 2)
        d = np.linalg.norm(bc[:, None] - tc[None], axis=2)
        du = np.linalg.norm(bu[:, None] - tu[None], axis=2)
        return d + self.uv_weight_mm * du

    def update(self, blobs: list[Blob], t_ns: int) -> list[TableObject]:
        tracks = list(self._tracks.values())
        matched_b: set[int] = set()
        if blobs and tracks:
            cost = self._cost(blobs, tracks)
            rows, cols = linear_sum_assignment(cost)
            for r, c in zip(rows, cols):
                tr = tracks[c]
                age_s = (t_ns - tr.last_seen_ns) / 1e9
                # a longer absence allows a wider move (picked up and put back elsewhere)
                limit = self.max_dist_mm * (1.0 + min(age_s, 10.0) / 2.0)
                if cost[r, c] < limit:
                    tr.blob, tr.last_seen_ns, tr.hits = blobs[r], t_ns, tr.hits + 1
                    tr.vote()
                    matched_b.add(r)
        for i, b in enumerate(blobs):
            if i not in matched_b:
                oid = f"obj{self._next}"
                self._next += 1
                self._tracks[oid] = _Track(oid, b, t_ns)
                self._tracks[oid].vote()
                logger.debug("new object %s at %s", oid, np.round(b.centroid_mm).tolist())
        for oid in [k for k, t in self._tracks.items() if t_ns - t.last_seen_ns > self.keep_ns]:
            del self._tracks[oid]
        return self.objects(t_ns)

    def objects(self, t_ns: int) -> list[TableObject]:
        out = []
        for t in self._tracks.values():
            if t.hits < self.min_hits:
                continue
            b = t.blob
            out.append(TableObject(t.object_id, self._labels.get(t.object_id) or t.label,
                                   vec3(b.centroid_mm), vec3(b.extent_mm), b.mean_uv, b.size_mm,
                                   t.last_seen_ns, "object", t.last_seen_ns < t_ns))
        return self._unique(out)

    def _unique(self, objs: list[TableObject]) -> list[TableObject]:
        """Objects that share a label get a side word (left to right as the child sees them)."""
        groups: dict[str, list[TableObject]] = {}
        for o in objs:
            groups.setdefault(o.label, []).append(o)
        renamed: dict[str, str] = {}
        for label, same in groups.items():
            if len(same) < 2:
                continue
            key = (label, tuple(sorted(o.object_id for o in same)))
            if key not in self._sides:  # decided once per group, so a small move never swaps the words
                if len(self._sides) > MAX_SIDE_GROUPS:
                    self._sides.clear()
                order = sorted(same, key=lambda o: -o.centroid_mm[1])  # +y is the child's left
                words = side_words(len(order))
                self._sides[key] = {o.object_id: f"{label} ({w})" for o, w in zip(order, words)}
            renamed.update(self._sides[key])
        if not renamed:
            return objs
        return [replace(o, label=renamed[o.object_id]) if o.object_id in renamed else o for o in objs]


def side_words(n: int) -> list[str]:
    """Words for n objects from the child's left to right."""
    if n == 2:
        return ["left", "right"]
    if n == 3:
        return ["left", "middle", "right"]
    return [f"{i} from left" for i in range(1, n + 1)]
