"""The table camera's saliency as its own stage (service/attention/saliency_stage.py): attention
reading a map made at its period answers as attention reading one made every frame, and the map
is recomputed only at its period, without decoding frames in between; map labels made for other
objects are refused, not used."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from gazetable.core.encoded import EncodedImage
from gazetable.core.rig import default_rig
from gazetable.core.types import Frame, FrameSet, GazeRay, TableObject
from gazetable.drivers.twin.observation import Box, BoxScene
from gazetable.service.attention import AttentionStage
from gazetable.service.attention.saliency_stage import SaliencyStage
from gazetable.service.attention.stages import static_targets
from gazetable.service.stage import FrameContext

RIG = default_rig()
TOP = RIG.sensor("oak_table")
P_NS = 33_333_333


def test_published_saliency_gives_the_same_posterior_and_is_computed_at_its_period():
    img, depth, _ = BoxScene([Box(1, (-100.0, 120.0, 30.0), (60.0, 60.0, 60.0), (30, 30, 220)),
                              Box(2, (150.0, -100.0, 40.0), (90.0, 90.0, 80.0), (220, 60, 30))], seed=0).render(
        TOP.camera, TOP.T_table_sensor)
    jpeg = cv2.imencode(".jpg", img)[1].reshape(-1)
    objs = [TableObject("obj1", "small red box", (-100.0, 120.0, 30.0), (60.0, 60.0, 60.0), (-0.1, 0.3), 104.0, 0),
            TableObject("obj2", "blue box", (150.0, -100.0, 40.0), (90.0, 90.0, 80.0), (0.3, -0.1), 155.0, 0)]
    objs += static_targets(RIG, 0)
    eye = np.asarray(RIG.child_eye_mm, dtype=float)
    sal_stage, every = SaliencyStage(period_s=0.2), SaliencyStage(period_s=0.0)
    at_period, each_frame = AttentionStage(), AttentionStage()
    frames = []
    for i in range(12):  # 0.37 s of FrameSets: the map is due at 0 and 0.2 s only
        enc = EncodedImage(jpeg, img.shape, source=f"oak_table frame {i}")
        frames.append(enc)
        outs = []
        for stage, first, image in ((at_period, sal_stage, enc),
                                    (each_frame, every, EncodedImage(jpeg, img.shape, source=f"copy {i}"))):
            fs = FrameSet(i, i * P_NS, {"oak_table": Frame("oak_table", i, i * P_NS, image, depth)})
            target = np.asarray(objs[i % 2].centroid_mm)
            d = (target - eye) / np.linalg.norm(target - eye)
            ctx = FrameContext(fs, RIG, child_code="C1")
            ctx.objects = list(objs)
            ctx.gaze = GazeRay(fs.t_ref_ns, tuple(eye), tuple(d), 0.9, "face_centre", head_yaw_deg=5.0)
            first.process(fs, ctx)
            assert ctx.saliency.image.shape == img.shape[:2]
            stage.process(fs, ctx)
            outs.append(ctx.attention)
        assert outs[0].posterior == outs[1].posterior and outs[0].map_target == outs[1].map_target
    assert sal_stage.computed == 2 and every.computed == 12
    # only the frames the map was computed from were decoded
    assert [k for k, e in enumerate(frames) if e.decoded] == [0, 7]  # 7 x 33.3 ms: the first >= 0.2 s


def test_map_labels_made_for_other_objects_are_refused():
    from gazetable.service.attention.prepared import MapLabelsStage

    rng = np.random.default_rng(1)
    objs = [TableObject("obj1", "small red box", (-100.0, 120.0, 30.0), (60.0, 60.0, 60.0), (-0.1, 0.3), 104.0, 0),
            TableObject("obj2", "blue box", (150.0, -100.0, 40.0), (90.0, 90.0, 80.0), (0.3, -0.1), 155.0, 0)]
    objs += static_targets(RIG, 0)
    table = np.c_[rng.uniform(-500, 500, 3000), rng.uniform(-350, 350, 3000), np.zeros(3000)]
    boxes = [np.asarray(o.centroid_mm) + rng.uniform(-0.5, 0.5, (800, 3)) * np.asarray(o.extent_mm)
             for o in objs if o.kind == "object"]
    pts = np.concatenate([table, *boxes])
    eye = np.asarray(RIG.child_eye_mm, dtype=float)
    prep = MapLabelsStage()
    fs = FrameSet(0, 0, {})
    for moved in (False, True):
        ctx0 = FrameContext(fs, RIG)
        ctx0.objects, ctx0.map_points_mm = list(objs), pts
        prep.process(fs, ctx0)  # the mapping thread's view of the objects
        seen = list(objs)
        if moved:  # attention's objects differ from those the labels were made for: it must not use them
            seen[0] = TableObject("obj1", "small red box", (-40.0, 120.0, 30.0), (60.0, 60.0, 60.0), (-0.1, 0.3),
                                  104.0, 0)
        ctx = FrameContext(fs, RIG, child_code="C1")
        ctx.objects, ctx.map_points_mm, ctx.map_labels = list(seen), pts, ctx0.map_labels
        d = np.asarray(seen[0].centroid_mm) - eye
        ctx.gaze = GazeRay(0, tuple(eye), tuple(d / np.linalg.norm(d)), 0.9, "face_centre", head_yaw_deg=5.0)
        if moved:
            with pytest.raises(ValueError, match="map labels were made for other objects"):
                AttentionStage().process(fs, ctx)
        else:
            AttentionStage().process(fs, ctx)
            assert float(ctx.attention_map.weights.max()) > 0 and ctx.attention.map_target == "obj1"
    assert prep.prepared == 1  # the same map and boxes: prepared once
