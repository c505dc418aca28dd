"""One source of truth for object labels: the tracker's labels are stable and unique per table,
a therapist's rename is checked (empty, too long, taken) and kept by the live stages."""

from __future__ import annotations

import numpy as np
import pytest

from gazetable.core.rig import default_rig
from gazetable.core.types import FrameSet
from gazetable.service.attention.stages import ObjectsStage, not_targets
from gazetable.service.attention.table import Blob
from gazetable.service.attention.tracker import ObjectTracker, side_words
from gazetable.service.stage import FrameContext
from gazetable.web.labels import MAX_LABEL_LEN, LabelError, check_label

BLUE = (0.0, 0.3)  # UV chroma of a blue object


def _blob(x: float, y: float, *, uv=BLUE, bgr=(200.0, 80.0, 40.0), fill: float = 0.78, size: float = 100.0) -> Blob:
    return Blob(np.array([x, y, size / 2]), np.array([size, size, size]), uv, bgr, float(np.linalg.norm([size] * 3)),
                size, fill)


def test_two_objects_with_one_description_get_side_words_kept_while_they_move():
    tr = ObjectTracker(min_hits=1)
    objs = tr.update([_blob(0.0, 200.0), _blob(10.0, -200.0)], 0)
    labels = {o.object_id: o.label for o in objs}
    assert sorted(labels.values()) == ["blue ball (left)", "blue ball (right)"]
    left = next(k for k, v in labels.items() if v.endswith("(left)"))
    assert next(o for o in objs if o.object_id == left).centroid_mm[1] > 0  # +y is the child's left
    # they pass each other (a small move each frame): the words stay with the objects
    for k in range(1, 6):
        objs = tr.update([_blob(0.0, 200.0 - 70 * k), _blob(10.0, -200.0 + 70 * k)], k * 100_000_000)
    assert {o.object_id: o.label for o in objs} == labels
    assert side_words(3) == ["left", "middle", "right"] and side_words(4)[0] == "1 from left"


def test_a_default_label_is_the_most_seen_so_it_does_not_flicker():
    tr = ObjectTracker(min_hits=1)
    fills = [0.95, 0.78, 0.95, 0.95, 0.78]  # box, ball, box, box, ball
    for k, fill in enumerate(fills):
        objs = tr.update([_blob(0.0, 0.0, fill=fill)], k * 100_000_000)
        assert len(objs) == 1
    assert objs[0].label == "blue box"


def test_a_therapist_label_wins_and_stays_for_the_id():
    tr = ObjectTracker(min_hits=1)
    oid = tr.update([_blob(0.0, 0.0)], 0)[0].object_id
    tr.set_label(oid, "  Tom's ball ")
    assert tr.objects(0)[0].label == "Tom's ball"
    with pytest.raises(ValueError, match="empty label"):
        tr.set_label(oid, "  ")


def test_the_objects_stage_takes_renames_and_ignores_the_robots_base():
    rig = default_rig()
    robot = rig.targets["robot"].position_mm
    kept = not_targets([_blob(float(robot[0]) - 60, float(robot[1])), _blob(0.0, 0.0)], rig)
    assert len(kept) == 1 and kept[0].centroid_mm[0] == 0.0
    stage = ObjectsStage()
    stage.tracker.update([_blob(0.0, 0.0)], 0)
    stage.tracker.update([_blob(0.0, 0.0)], 1)
    oid = stage.tracker.objects(1)[0].object_id
    stage.set_label(oid, "red car")
    ctx = FrameContext(FrameSet(1, 2, {}), rig)
    stage.process(ctx.frameset, ctx)
    assert [o.label for o in ctx.objects if o.object_id == oid] == ["red car"]


@pytest.mark.parametrize("label,status,words", [
    ("   ", 422, "empty"),
    ("x" * (MAX_LABEL_LEN + 1), 422, f"at most {MAX_LABEL_LEN}"),
    ("a<b>", 422, "'<'"),
    ("Red Car", 409, "already object obj2's"),
])
def test_bad_renames_are_refused_with_the_reason(label, status, words):
    objects = [{"object_id": "obj1", "label": "blue ball"}, {"object_id": "obj2", "label": "red car"}]
    with pytest.raises(LabelError, match=words) as e:
        check_label(label, object_id="obj1", objects=objects)
    assert e.value.status == status
    assert check_label("  red car ", object_id="obj2", objects=objects) == "red car"  # its own label again
