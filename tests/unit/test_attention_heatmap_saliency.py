"""Bottom-up saliency of the heatmap (issue 5 item 3): colour contrast vs the spectral residual."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from gazetable.core.rig import default_rig
from gazetable.drivers.twin.observation import Box, BoxScene
from gazetable.service.attention.heatmap import attention_heatmap, colour_contrast_saliency, saliency_map
from tests.unit.test_attention_heatmap import map_points_and_labels

TOP = default_rig().sensor("oak_table")
YELLOW, BLUE = (30, 200, 230), (220, 60, 30)  # BGR; yellow's luminance is close to the beige table's


def _scene() -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Table image, id buffer, map points above the table and their labels: a yellow and a blue box."""
    boxes = [Box(1, (-120.0, -40.0, 40.0), (80.0, 80.0, 80.0), YELLOW),
             Box(2, (110.0, 80.0, 40.0), (80.0, 80.0, 80.0), BLUE)]
    img, depth, ids = BoxScene(boxes, seed=4).render(TOP.camera, TOP.T_table_sensor)
    pts, lab = map_points_and_labels(boxes, depth)
    return img, ids, pts, lab


def _inner(mask: np.ndarray, px: int = 7) -> np.ndarray:
    return cv2.erode(mask.astype(np.uint8), np.ones((px, px), np.uint8)).astype(bool)


def test_colour_contrast_lights_a_low_luminance_contrast_box_over_its_whole_surface() -> None:
    img, ids, _, _ = _scene()
    table = _inner(ids == 0, 15)
    yellow = _inner(ids == 1)
    assert yellow.sum() > 100 and table.sum() > 10000
    con, spec = saliency_map(img), saliency_map(img, method="spectral")
    assert con.dtype == np.float32 and con.shape == img.shape[:2] and 0.0 <= con.min() and con.max() == 1.0
    blue = _inner(ids == 2)
    # the yellow box stands out from the table top, and about as much as the blue one; the grey
    # spectral residual leaves it dark beside the blue box (the cause of the box scenes' low PR-AUC)
    assert con[yellow].mean() > 1.3 * con[table].mean()
    assert con[yellow].mean() > 0.5 * con[blue].mean()
    assert spec[yellow].mean() < 0.2 * spec[blue].mean()
    # the half-size computation (the stage's default, ~3x cheaper) is the full-size map, slightly smoother
    full = colour_contrast_saliency(img, downscale=1)
    assert full.shape == con.shape and np.mean(np.abs(full - con)) < 0.02
    assert abs(full[yellow].mean() - con[yellow].mean()) < 0.05
    # over the whole surface, not only at the rim: the interior is nearly as salient as the box's best
    assert np.percentile(con[yellow], 10) > 0.8 * con[ids == 1].max()


def test_full_heatmap_ranks_the_looked_at_box_above_its_surroundings() -> None:
    img, ids, pts, lab = _scene()
    w = np.where(lab == 0, 1.0, 0.0).astype(np.float32)  # the yellow box is looked at
    near = cv2.dilate((ids == 1).astype(np.uint8), np.ones((41, 41), np.uint8)).astype(bool) & (ids != 1)
    inner = _inner(ids == 1)
    margin = {}
    for method in ("contrast", "spectral"):
        hm = attention_heatmap(pts, w, TOP.camera, TOP.T_table_sensor, image_bgr=img, splat_mm=5.0, labels=lab,
                               saliency_method=method)
        margin[method] = np.percentile(hm[inner], 10) - np.percentile(hm[near], 90)
    # with colour contrast the box's interior beats the blur's halo on the table next to it, by more
    # than with the spectral residual (which lights the rim, not the yellow face)
    assert margin["contrast"] > 0.0
    assert margin["contrast"] > margin["spectral"]


def test_saliency_input_handling() -> None:
    with pytest.raises(ValueError, match="saliency method"):
        saliency_map(np.zeros((4, 4, 3), np.uint8), method="itti")
    flat = saliency_map(np.full((20, 30, 3), 90, np.uint8))  # nothing stands out: uniform, not NaN
    assert flat.shape == (20, 30) and np.all(flat == 1.0)
    assert saliency_map(np.zeros((20, 30), np.uint8)).shape == (20, 30)  # not a colour image: uniform
    img = np.full((40, 60, 3), 90, np.uint8)
    img[10:20, 10:20] = (0, 0, 255)
    as_float = colour_contrast_saliency(img.astype(np.float32))
    assert np.allclose(as_float, colour_contrast_saliency(img), atol=0.01)  # float input: rounded to 8 bits after the blur
    bgra = cv2.cvtColor(img, cv2.COLOR_BGR2BGRA)
    assert np.allclose(colour_contrast_saliency(bgra), colour_contrast_saliency(img))
    assert as_float[15, 15] == 1.0 and as_float[35, 50] < 0.3
