"""Attention's inputs are cached where they only change with the map, the objects or the saliency.

Stages that keep their caches across FrameSets (the map labels, the saliency, attention's
per-target saliency) must answer exactly like fresh stages that compute everything from scratch
for each one, while the map array, the objects and the gaze change under them.
"""

from __future__ import annotations

import numpy as np

from gazetable.core.rig import default_rig
from gazetable.core.types import Frame, FrameSet, GazeRay, TableObject
from gazetable.drivers.twin.observation import Box, BoxScene
from gazetable.service.attention import AttentionStage
from gazetable.service.attention.prepared import MapLabelsStage
from gazetable.service.attention.saliency_stage import SaliencyStage
from gazetable.service.attention.stages import static_targets
from gazetable.service.stage import FrameContext

RIG = default_rig()
TOP = RIG.sensor("oak_table")


def _box_surface(centre: np.ndarray, size: np.ndarray, step_mm: float = 6.0) -> np.ndarray:
    """Points on the five visible faces of a box standing on the table (a 6 mm voxel map's view)."""
    g = [np.arange(-s / 2, s / 2 + 1e-6, step_mm) for s in size]
    out = []
    for axis in range(3):
        a, b = [k for k in range(3) if k != axis]
        ua, ub = np.meshgrid(g[a], g[b], indexing="ij")
        for side in (-0.5, 0.5):
            if axis == 2 and side < 0:
                continue  # the bottom rests on the table
            p = np.zeros((ua.size, 3))
            p[:, a], p[:, b], p[:, axis] = ua.ravel(), ub.ravel(), side * size[axis]
            out.append(p)
    return np.concatenate(out) + centre


def _objects(red_x_mm: float) -> list[TableObject]:
    objs = [TableObject("obj1", "small red box", (red_x_mm, 120.0, 30.0), (60.0, 60.0, 60.0), (-0.1, 0.3), 104.0, 0),
            TableObject("obj2", "blue box", (150.0, -100.0, 40.0), (90.0, 90.0, 80.0), (0.3, -0.1), 155.0, 0)]
    return objs + static_targets(RIG, 0)


def _map(objs: list[TableObject], rng: np.random.Generator) -> np.ndarray:
    table = np.c_[rng.uniform(-500, 500, 2000), rng.uniform(-350, 350, 2000), np.zeros(2000)]
    boxes = [_box_surface(np.asarray(o.centroid_mm), np.asarray(o.extent_mm)) for o in objs if o.kind == "object"]
    return np.concatenate([table, *boxes])


def test_cached_stage_answers_like_a_fresh_one_every_frame():
    rng = np.random.default_rng(0)
    img, depth, _ = BoxScene([Box(1, (-100.0, 120.0, 30.0), (60.0, 60.0, 60.0), (30, 30, 220))], seed=0).render(
        TOP.camera, TOP.T_table_sensor)
    eye = np.asarray(RIG.child_eye_mm, dtype=float)
    kept = (SaliencyStage(period_s=10.0), MapLabelsStage(), AttentionStage())
    objs_a, objs_b = _objects(-100.0), _objects(-60.0)  # the red box moves at frame 4
    map_a = _map(objs_a, rng)
    map_b = _map(objs_b, rng)
    checked = 0
    for i in range(7):
        objs = objs_a if i < 4 else objs_b
        pts = map_a if i < 3 else map_b  # MapStage hands out the same array between its updates
        target = np.asarray(objs[i % 2].centroid_mm) + rng.normal(0, 15.0, 3)
        d = (target - eye) / np.linalg.norm(target - eye)
        fs = FrameSet(i, i * 33_000_000, {"oak_table": Frame("oak_table", i, i * 33_000_000, img, depth)})
        outs = []
        for stages in (kept, (SaliencyStage(period_s=10.0), MapLabelsStage(), AttentionStage())):
            ctx = FrameContext(fs, RIG, child_code="C1")
            ctx.objects = list(objs)
            ctx.map_points_mm = pts
            ctx.gaze = GazeRay(fs.t_ref_ns, tuple(eye), tuple(d), 0.9, "face_centre", head_yaw_deg=5.0)
            for stage in stages:
                stage.process(fs, ctx)
            outs.append(ctx)
        a, b = outs
        assert a.attention.posterior == b.attention.posterior and a.attention.map_target == b.attention.map_target
        assert a.attention.error == ""
        if b.attention_map is not None:
            checked += 1
            assert np.array_equal(a.attention_map.points_mm, b.attention_map.points_mm)
            assert np.array_equal(a.attention_map.weights, b.attention_map.weights)
            assert a.attention_map.mass == b.attention_map.mass
            assert float(b.attention_map.weights.max()) > 0
    assert checked == 7
    assert kept[1].prepared == 3  # the map filter ran once per map array or objects change, not once per frame
