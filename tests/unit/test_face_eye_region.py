"""The eye-centre search on the eyes' grey region gives the full image's answer."""

from __future__ import annotations

import cv2
import numpy as np

from gazetable.service.perception.eye_centre import localise_eye_centre
from gazetable.service.perception.face_model import EYE_CORNERS, EYE_LIDS
from gazetable.service.perception.face_stage import eye_region_gray


def _face(rng: np.random.Generator, eyes_px: list[tuple[float, float]], width_px: float) -> tuple[np.ndarray, np.ndarray]:
    img = rng.integers(120, 200, (720, 1280, 3), dtype=np.uint8)
    lm = np.full((478, 2), np.nan)
    for e, (cx, cy) in enumerate(eyes_px):
        cv2.ellipse(img, (int(cx), int(cy)), (int(width_px / 2), int(width_px / 4)), 0, 0, 360, (235, 235, 235), -1)
        cv2.circle(img, (int(cx + 3), int(cy)), int(0.2 * width_px), (40, 30, 30), -1)
        lm[EYE_CORNERS[e]] = [(cx - width_px / 2, cy), (cx + width_px / 2, cy)]
        lm[EYE_LIDS[e]] = [(cx, cy - width_px / 4), (cx, cy + width_px / 4)]
    return img, lm


def test_region_search_equals_the_full_image_search_also_at_the_border():
    rng = np.random.default_rng(3)
    for eyes in ([(600.0, 300.0), (660.0, 302.0)], [(14.0, 10.0), (60.0, 12.0)]):  # centre, and the top-left edge
        img, lm = _face(rng, eyes, 30.0)
        gray, off = eye_region_gray(img, lm)
        full = cv2.cvtColor(img, cv2.COLOR_BGR2GRAY)
        assert gray.size < full.size / 20 and np.array_equal(gray, full[int(off[1]):int(off[1]) + gray.shape[0],
                                                                         int(off[0]):int(off[0]) + gray.shape[1]])
        for e in range(2):
            c = lm[EYE_CORNERS[e]]
            a = localise_eye_centre(full, c[0], c[1], lids_px=lm[EYE_LIDS[e]])
            b = localise_eye_centre(gray, c[0] - off, c[1] - off, lids_px=lm[EYE_LIDS[e]] - off)
            assert a is not None and b is not None
            assert np.abs(a.centre_px - (b.centre_px + off)).max() < 0.05  # warpAffine's 1/32 px grid


def test_no_usable_landmarks_falls_back_to_the_whole_image():
    img = np.zeros((48, 64, 3), np.uint8)
    gray, off = eye_region_gray(img, np.full((478, 2), np.nan))
    assert gray.shape == (48, 64) and np.array_equal(off, [0.0, 0.0])


def test_region_holds_every_eye_patch_footprint_for_tilted_eyes():
    """The eye patch (1.3 x 0.8 eye widths around the corners' midpoint, along the corner line)
    lies inside the region, or the region reaches the image edge there (same replicated border)."""
    rng = np.random.default_rng(7)
    for _ in range(50):
        lm = np.full((478, 2), np.nan)
        centre = rng.uniform([0, 0], [1280, 720])
        width = rng.uniform(10, 60)
        tilt = rng.uniform(-0.8, 0.8)
        axis = np.array([np.cos(tilt), np.sin(tilt)])
        normal = np.array([-axis[1], axis[0]])
        for e, dx in enumerate((-1.2 * width, 1.2 * width)):
            c = centre + dx * axis
            lm[EYE_CORNERS[e]] = [c - width / 2 * axis, c + width / 2 * axis]
            lm[EYE_LIDS[e]] = [c - width / 5 * normal, c + width / 5 * normal]
        img = np.zeros((720, 1280, 3), np.uint8)
        gray, off = eye_region_gray(img, lm)
        lo, hi = off, off + gray.shape[::-1]
        for e in range(2):
            n, t = lm[EYE_CORNERS[e]]
            mid, L = (n + t) / 2, np.linalg.norm(t - n)
            for su, sv in ((-0.65, -0.4), (-0.65, 0.4), (0.65, -0.4), (0.65, 0.4)):
                p = mid + su * L * axis + sv * L * normal
                inside = (p >= lo - 1) | (lo <= 0)
                inside_hi = (p <= hi + 1) | (hi >= [1280, 720])
                assert inside.all() and inside_hi.all(), (p, lo, hi)
