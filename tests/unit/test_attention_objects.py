"""Table plane, objects with stable ids and labels, and the voxel map (issue 5 items 1-2)."""

from __future__ import annotations

import numpy as np
import pytest

from gazetable.core.rig import default_rig
from gazetable.core.types import Frame, FrameSet
from gazetable.drivers.twin.observation import Box, BoxScene
from gazetable.service.attention.stages import ObjectsStage
from gazetable.service.attention.table import TablePlane, fit_plane_ransac
from gazetable.service.attention.voxelmap import VoxelMap
from gazetable.service.stage import FrameContext

RIG = default_rig()
TOP = RIG.sensor("oak_table")
RED, BLUE = (30, 30, 220), (220, 60, 30)


def _frameset(scene: BoxScene, t_ms: int, *, dropout: float = 0.0) -> FrameSet:
    img, depth, _ = scene.render(TOP.camera, TOP.T_table_sensor, depth_noise_mm=1.0, dropout=dropout)
    f = Frame("oak_table", t_ms, t_ms * 1_000_000, img, depth)
    return FrameSet(t_ms, t_ms * 1_000_000, {"oak_table": f})


def _run(stage: ObjectsStage, scene: BoxScene, t_ms: int, **kw) -> list:
    fs = _frameset(scene, t_ms, **kw)
    ctx = FrameContext(fs, RIG)
    stage.process(fs, ctx)
    return [o for o in ctx.objects if o.kind == "object"]


def test_ransac_finds_the_table_plane_through_clutter():
    rng = np.random.default_rng(0)
    table = np.c_[rng.uniform(-600, 600, 3000), rng.uniform(-400, 400, 3000), rng.normal(5.0, 1.0, 3000)]
    clutter = rng.uniform([-600, -400, 20], [600, 400, 300], (1000, 3))
    n, d = fit_plane_ransac(np.r_[table, clutter])
    assert n[2] > 0.999 and d == pytest.approx(-5.0, abs=0.5)
    plane = TablePlane()
    for _ in range(30):
        plane.update(np.r_[table, clutter])
    assert plane.locked and plane.offset_mm == pytest.approx(-5.0, abs=0.5)


def test_plane_ignores_a_far_parallel_plane_once_converged_yet_leaves_a_far_prior():
    rng = np.random.default_rng(1)
    table = np.c_[rng.uniform(-600, 600, 3000), rng.uniform(-400, 400, 3000), rng.normal(5.0, 1.0, 3000)]
    lid = table + [0.0, 0.0, 800.0]  # e.g. an arm or a lid filling the view, parallel to the table
    plane = TablePlane(prior=(0.0, 0.0, 1.0, 200.0), lock_after=1000)  # the prior 205 mm off
    for _ in range(40):
        plane.update(table)
    assert plane.offset_mm == pytest.approx(-5.0, abs=0.5) and plane.converged
    plane.update(lid)
    assert plane.offset_mm == pytest.approx(-5.0, abs=0.5)  # refused: the blend would have moved 160 mm


def test_map_insert_merges_keys_like_a_set_union():
    rng = np.random.default_rng(2)
    vm = VoxelMap(voxel_mm=10.0)
    seen: set[tuple[float, ...]] = set()
    for _ in range(5):
        p = rng.uniform([-300, -300, 0], [300, 300, 200], (3000, 3))
        before = len(seen)
        seen |= {tuple(v) for v in ((np.floor((p - vm.lo) / 10.0) + 0.5) * 10.0 + vm.lo).tolist()}
        assert vm.insert(p) == len(seen) - before
        pts = vm.points()
        assert len(pts) == len(seen) and {tuple(v) for v in pts.tolist()} == seen
        assert np.all(np.diff(vm._keys) > 0)  # sorted and unique, as erase/insert expect


def test_objects_get_stable_ids_labels_and_survive_pick_up_and_put_back():
    small_red = Box(1, (-100.0, 150.0, 30.0), (60.0, 60.0, 60.0), RED)
    big_blue = Box(2, (200.0, -150.0, 60.0), (200.0, 150.0, 120.0), BLUE)
    stage = ObjectsStage()
    for t in range(3):
        objs = _run(stage, BoxScene([small_red, big_blue], seed=t), t * 100)
    assert len(objs) == 2
    by_label = {o.label: o for o in objs}
    assert set(by_label) == {"small red box", "large blue box"}, by_label.keys()
    red_id = by_label["small red box"].object_id
    assert np.allclose(by_label["small red box"].centroid_mm[:2], (-100, 150), atol=15)
    # picked up (gone for a while), then put back 6 cm away: same id
    for t in range(3, 6):
        objs = _run(stage, BoxScene([big_blue], seed=t), t * 100)
    assert {o.label for o in objs if not o.stale} == {"large blue box"}
    moved = Box(1, (-40.0, 150.0, 30.0), (60.0, 60.0, 60.0), RED)
    for t in range(6, 8):
        objs = _run(stage, BoxScene([moved, big_blue], seed=t), t * 100)
    ids = {o.label: o.object_id for o in objs if not o.stale}
    assert ids["small red box"] == red_id
    stage.tracker.set_label(red_id, "Tom's cube")
    assert "Tom's cube" in {o.label for o in stage.tracker.objects(800 * 1_000_000)}


@pytest.mark.parametrize("boxes,dropout", [
    ([], 0.0),  # empty table
    ([Box(1, (0.0, 0.0, 40.0), (1300.0, 900.0, 80.0), RED)], 0.0),  # larger than the table
    ([Box(1, (0.0, 0.0, 30.0), (60.0, 60.0, 60.0), RED)], 0.97),  # depth full of holes
])
def test_bad_scenes_give_no_objects_and_never_raise(boxes, dropout):
    stage = ObjectsStage()
    for t in range(3):
        objs = _run(stage, BoxScene(boxes, seed=t), t * 100, dropout=dropout)
    assert objs == []


def test_map_erases_before_insert_and_keeps_the_child_out():
    box_a = Box(1, (-100.0, 0.0, 40.0), (80.0, 80.0, 80.0), RED)
    box_b = Box(1, (250.0, 0.0, 40.0), (80.0, 80.0, 80.0), RED)
    vm = VoxelMap(voxel_mm=8.0)
    _, depth_a, _ = BoxScene([box_a]).render(TOP.camera, TOP.T_table_sensor)
    vm.update(depth_a, TOP.camera, TOP.T_table_sensor, stride=2)
    def above(pts, c):
        return np.sum((np.abs(pts[:, 0] - c[0]) < 35) & (np.abs(pts[:, 1]) < 35) & (pts[:, 2] > 60))
    assert above(vm.points(), box_a.centre_mm) > 20
    _, depth_b, _ = BoxScene([box_b]).render(TOP.camera, TOP.T_table_sensor)
    erased, _ = vm.update(depth_b, TOP.camera, TOP.T_table_sensor, stride=2)
    pts = vm.points()
    assert erased > 0 and above(pts, box_a.centre_mm) == 0 and above(pts, box_b.centre_mm) > 20  # no ghost
    head = np.array([-450.0, 0.0, 300.0])
    n = vm.insert(head + np.random.default_rng(0).normal(0, 40, (500, 3)), exclude_centre_mm=head,
                  exclude_radius_mm=160.0, body_half_width_mm=200.0)
    assert n == 0
