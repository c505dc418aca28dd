"""Seed 002 Eq. (1) eye-centre localisation on drawn eyes with known iris centres."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from gazetable.service.perception.eye_centre import (circle_kernel, convolve_kernel, localise_eye_centre,
                                                     localise_in_patch)


def draw_eye(rng: np.random.Generator, *, L: float, angle_deg: float = 0.0, iris_frac: float = 0.21,
             noise: float = 4.0) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Skin, a sclera ellipse, iris and pupil (anti-aliased, sub-pixel centre), clipped by the lids."""
    h, w = 120, 160
    c = np.array([w / 2, h / 2]) + rng.uniform(-3, 3, 2)
    a = np.radians(angle_deg)
    u = np.array([np.cos(a), np.sin(a)])
    nasal, temporal = c - u * L / 2, c + u * L / 2
    axes = (int(L / 2), int(L * 0.22))
    base = np.full((h, w), 150, np.uint8)
    cv2.ellipse(base, (int(c[0]), int(c[1])), axes, angle_deg, 0, 360, 225, -1, cv2.LINE_AA)
    eye_mask = np.zeros((h, w), np.uint8)
    cv2.ellipse(eye_mask, (int(c[0]), int(c[1])), axes, angle_deg, 0, 360, 255, -1)
    R = np.array([[np.cos(a), -np.sin(a)], [np.sin(a), np.cos(a)]])
    ic = c + R @ np.array([rng.uniform(-0.18, 0.18) * L, rng.uniform(-0.04, 0.04) * L])
    shift = 4
    sub = (int(round(ic[0] * 16)), int(round(ic[1] * 16)))
    iris = np.zeros((h, w), np.uint8)
    cv2.circle(iris, sub, int(iris_frac * L * 16), 255, -1, cv2.LINE_AA, shift)
    pupil = np.zeros((h, w), np.uint8)
    cv2.circle(pupil, sub, int(iris_frac * L * 0.45 * 16), 255, -1, cv2.LINE_AA, shift)
    out = base.astype(np.float32)
    m = eye_mask / 255.0
    out = out * (1 - iris / 255.0 * m) + 80 * iris / 255.0 * m
    out = out * (1 - pupil / 255.0 * m) + 25 * pupil / 255.0 * m
    out += rng.normal(0, noise, out.shape)
    return np.clip(out, 0, 255).astype(np.uint8), nasal, temporal, ic


def test_kernels_leave_out_top_and_bottom_arcs_and_are_normalised():
    k = circle_kernel(10, centre_weight=0.0)
    assert k.shape == (21, 21)
    assert k.sum() == pytest.approx(1.0, abs=1e-5)
    assert k[0, 10] == 0 and k[20, 10] == 0  # straight up / down are left out
    assert k[10, 0] > 0 and k[10, 20] > 0  # left / right are on the circle
    # No weight within 18 deg of vertical.
    yy, xx = np.nonzero(k)
    ang = np.degrees(np.arctan2(np.abs(xx - 10), np.abs(yy - 10)))
    assert ang.min() >= 18.0
    kc = circle_kernel(10, centre_weight=0.5)
    assert kc.sum() == pytest.approx(1.5, abs=1e-5) and kc[10, 10] > kc[10, 9] > kc[10, 7]  # centre blob


@pytest.mark.parametrize("radius", [3, 8, 14])
def test_tiled_convolution_equals_one_filter2d(radius):
    img = np.random.default_rng(radius).uniform(0, 255, (37, 61)).astype(np.float32)
    direct = cv2.filter2D(img, cv2.CV_32F, circle_kernel(radius, centre_weight=0.5), borderType=cv2.BORDER_REPLICATE)
    np.testing.assert_allclose(convolve_kernel(img, radius, centre_weight=0.5), direct, atol=1e-3)


def test_patch_argmax_finds_a_dark_disc_and_its_radius():
    patch = np.full((40, 60), 220, np.uint8)
    cv2.circle(patch, (33, 21), 9, 70, -1)
    x, y, r, score = localise_in_patch(patch, r_min=5, r_max=14)
    assert abs(x - 33) <= 1 and abs(y - 21) <= 1 and abs(r - 9) <= 1 and score > 0


def test_drawn_eyes_centres_within_a_small_share_of_the_eye_width():
    rng = np.random.default_rng(7)
    errs = []
    for _ in range(30):
        L = rng.uniform(16, 48)
        img, n, t, ic = draw_eye(rng, L=L, angle_deg=rng.uniform(-25, 25))
        res = localise_eye_centre(img, n, t)
        assert res is not None
        errs.append(np.linalg.norm(res.centre_px - ic) / L)
        assert 0.1 * L < res.radius_px < 0.35 * L
    errs = np.array(errs)
    # Seed 002's e <= 0.05 (pupil size) is ~0.11 eye widths when the inter-ocular distance is ~2.2 L.
    assert np.median(errs) < 0.03
    assert np.mean(errs < 0.11) >= 0.9


def test_lid_mask_and_bad_inputs():
    rng = np.random.default_rng(3)
    img, n, t, ic = draw_eye(rng, L=36)
    c = 0.5 * (n + t)
    res = localise_eye_centre(img, n, t, lids_px=np.array([c + [0, -8], c + [0, 8]]))
    assert res is not None and np.linalg.norm(res.centre_px - ic) < 0.1 * 36
    assert localise_eye_centre(img, n, n + [2, 0]) is None  # a 2-px eye
    assert localise_eye_centre(img, np.array([np.nan, 1.0]), t) is None
