"""The projected attention heatmap (seed 000): splat radius, object-wise weights (issue 5 item 3)."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from gazetable.core.rig import default_rig
from gazetable.drivers.twin.observation import Box, BoxScene
from gazetable.service.attention.heatmap import attention_heatmap, object_max_weights, splat_radius_px
from gazetable.service.attention.voxelmap import VoxelMap

RIG = default_rig()
TOP = RIG.sensor("oak_table")


def _scene() -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Map points above the table of two boxes, their labels, and the table camera's id buffer."""
    boxes = [Box(1, (-100.0, -60.0, 40.0), (80.0, 80.0, 80.0), (30, 30, 220)),
             Box(2, (120.0, 90.0, 30.0), (60.0, 60.0, 60.0), (40, 200, 40))]
    scene = BoxScene(boxes, seed=3)
    _, depth, ids = scene.render(TOP.camera, TOP.T_table_sensor)
    pts, lab = map_points_and_labels(boxes, depth)
    return pts, lab, ids


def map_points_and_labels(boxes: list[Box], depth_mm: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The table camera's depth in a 5 mm voxel map: points above the table, labelled by box index."""
    vm = VoxelMap(voxel_mm=5.0)
    vm.update(depth_mm, TOP.camera, TOP.T_table_sensor, stride=1)
    pts = vm.points()
    pts = pts[pts[:, 2] > 8.0]
    lab = np.full(pts.shape[0], -1, dtype=np.int64)
    for k, b in enumerate(boxes):
        inside = np.all(np.abs(pts - np.asarray(b.centre_mm)) <= np.asarray(b.size_mm) / 2 + 10.0, axis=1)
        lab[inside] = k
    return pts, lab


def test_object_max_weights_spreads_an_objects_best_weight_and_keeps_unlabelled_points() -> None:
    w = np.array([0.9, 0.1, 0.0, 0.4, 0.7], dtype=np.float32)
    lab = np.array([0, 0, 0, 1, -1])
    assert object_max_weights(w, lab).tolist() == pytest.approx([0.9, 0.9, 0.9, 0.4, 0.7])
    assert object_max_weights(w, lab, share=0.5).tolist() == pytest.approx([0.9, 0.5, 0.45, 0.4, 0.7])
    assert object_max_weights(w, None) is not None and np.array_equal(object_max_weights(w, None), w)
    with pytest.raises(ValueError, match="labels"):
        object_max_weights(w, lab[:3])


def test_splat_radius_closes_voxel_gaps_and_grows_when_nearer() -> None:
    assert splat_radius_px(TOP.camera, 1250.0, 5.0) == 1  # 5 mm voxels ~1.8 px apart from the table camera
    assert splat_radius_px(TOP.camera, 300.0, 5.0) == 4
    assert splat_radius_px(TOP.camera, float("nan"), 5.0) == 1


def test_heat_stays_on_the_looked_at_object() -> None:
    pts, lab, ids = _scene()
    # a sightline grazing box 1's near edge: point weights fall off across the box
    w = np.exp(-0.5 * (np.linalg.norm(pts[:, :2] - np.array([-140.0, -60.0]), axis=1) / 30.0) ** 2)
    on = ids == 1
    auto = attention_heatmap(pts, w, TOP.camera, TOP.T_table_sensor, splat_mm=5.0)
    wide = attention_heatmap(pts, w, TOP.camera, TOP.T_table_sensor, dilate_px=5)
    # a splat of the voxels' size puts more of the heat on the object than the old 5 px dilation
    assert auto[on].sum() / auto.sum() > wide[on].sum() / wide.sum()
    whole = attention_heatmap(pts, w, TOP.camera, TOP.T_table_sensor, splat_mm=5.0, labels=lab, object_share=1.0)
    half = attention_heatmap(pts, w, TOP.camera, TOP.T_table_sensor, splat_mm=5.0, labels=lab)  # the default
    inner = cv2.erode(on.astype(np.uint8), np.ones((13, 13), np.uint8)).astype(bool)  # away from the blur at the rim
    assert inner.sum() > 50
    # with labels the object is lit as a whole: its far side is as hot as its grazed edge
    assert np.percentile(whole[inner], 10) > 0.7
    assert np.percentile(auto[inner], 10) < 0.5  # point weights alone leave the far side cold
    assert np.percentile(auto[inner], 10) < np.percentile(half[inner], 10) < np.percentile(whole[inner], 10)
    assert whole[ids == 2].max() < 0.05  # the other box got no weight, and gets none through the labels
