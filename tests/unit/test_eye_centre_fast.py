"""The FFT eye-centre responses equal the former filter2D loop: same argmax (r, y, x), D within 1e-6.

Three patch sets: uniform noise, drawn eyes (dark iris/pupil discs at sub-pixel centres and radii on
a bright sclera) and real twin eye patches (face-camera frames of a cached bench render, warped by
the true eye corners as ``localise_eye_centre`` warps them; skipped when no render is cached).
"""

from __future__ import annotations

import json
from pathlib import Path

import cv2
import numpy as np
import pytest

from gazetable.core.models import default_data_dir
from gazetable.service.perception.eye_centre import (DEFAULT_CENTRE_WEIGHT, PATCH_EYE_WIDTH_PX,
                                                     _responses_reference, _stack_responses,
                                                     localise_in_patch)

REL_TOL = 1e-6
PATCH_SHAPE = (int(round(0.8 * PATCH_EYE_WIDTH_PX)), int(round(1.3 * PATCH_EYE_WIDTH_PX)))  # as localise_eye_centre
RADII = np.arange(6, 16)  # localise_eye_centre's range at the default iris_to_width


def assert_same(gray: np.ndarray, radii: np.ndarray = RADII, centre_weight: float = DEFAULT_CENTRE_WEIGHT) -> None:
    new = _stack_responses(gray, radii, centre_weight)
    ref = _responses_reference(gray, radii, centre_weight)
    assert new.shape == ref.shape and new.dtype == ref.dtype == np.float32
    assert np.array_equal(new != 0, ref != 0)  # the same border positions are left out
    nz = ref != 0
    if not nz.any():
        return
    rel = np.abs(new[nz].astype(np.float64) - ref[nz]) / np.abs(ref[nz])
    assert rel.max() <= REL_TOL
    assert np.unravel_index(np.argmax(new), new.shape) == np.unravel_index(np.argmax(ref), ref.shape)


def drawn_eye(rng: np.random.Generator) -> np.ndarray:
    """A bright sclera band with a dark iris and darker pupil, anti-aliased at a sub-pixel centre."""
    h, w = PATCH_SHAPE
    img = np.full((h, w), 200.0) + rng.normal(0, 3, (h, w))
    shift = 4  # 1/16 px
    c = (int(round(rng.uniform(16, w - 16) * 16)), int(round(rng.uniform(14, h - 14) * 16)))
    r_iris = rng.uniform(6.5, 14.5)
    for radius, level in ((r_iris, 70.0), (r_iris * rng.uniform(0.3, 0.5), 20.0)):
        m = np.zeros((h, w), np.uint8)
        cv2.circle(m, c, int(radius * 16), 255, -1, cv2.LINE_AA, shift)
        a = m / 255.0
        img = img * (1 - a) + level * a
    return np.clip(img, 0, 255).astype(np.uint8)


def test_random_patches_of_many_shapes_and_radii():
    rng = np.random.default_rng(11)
    for i in range(40):
        h, w = int(rng.integers(15, 60)), int(rng.integers(15, 90))
        r_max = max(2, (min(h, w) - 3) // 2)
        radii = np.arange(2, r_max + 1)
        scale = 255.0 if i % 2 else 12.0  # dark patches make I_r small, where a ratio is most sensitive
        assert_same(rng.uniform(0, scale, (h, w)).astype(np.uint8), radii, float(rng.choice([0.0, 0.5, 4.0])))
    # Radii need not be contiguous; a patch too small for any ring gives an all-zero stack.
    assert_same(rng.uniform(0, 255, PATCH_SHAPE).astype(np.uint8), np.array([3, 7, 12]))
    tiny = rng.uniform(0, 255, (9, 9)).astype(np.uint8)
    assert not _stack_responses(tiny, np.array([5, 6]), 4.0).any()
    assert_same(tiny, np.array([5, 6]))


def test_drawn_eyes():
    rng = np.random.default_rng(5)
    for _ in range(40):
        assert_same(drawn_eye(rng))


def test_lid_mask_argmax_matches_the_masked_reference():
    rng = np.random.default_rng(9)
    for _ in range(10):
        patch = drawn_eye(rng)
        mask = np.zeros(PATCH_SHAPE, bool)
        y0 = int(rng.integers(5, 15))
        mask[y0:y0 + int(rng.integers(8, 20)), :] = True
        x, y, r, score = localise_in_patch(patch, r_min=int(RADII[0]), r_max=int(RADII[-1]), valid_mask=mask)
        ref = _responses_reference(patch, RADII, DEFAULT_CENTRE_WEIGHT) * mask[None]
        ri, ry, rx = np.unravel_index(np.argmax(ref), ref.shape)
        assert int(RADII[ri]) == r and abs(x - rx) <= 0.5 and abs(y - ry) <= 0.5
        assert score == pytest.approx(float(ref[ri, ry, rx]), rel=REL_TOL)


def twin_eye_patches(*, max_frames: int) -> list[np.ndarray]:
    """Eye patches from a cached twin render, warped by the true corners like ``localise_eye_centre``."""
    root = default_data_dir() / "bench_cache"
    # One render of each scenario: frontal gaze targets and the head-yaw sweep (oblique eyes).
    sessions = [s for pat in ("gaze_eval_s*_f2_dall_4", "yaw_sweep_s*_f2_dall_4") for s in sorted(root.glob(pat))[:1]]
    patches: list[np.ndarray] = []
    ph, pw = PATCH_SHAPE
    for sess in sessions:
        for cam in ("face_centre", "face_left", "face_right"):
            video, meta = sess / f"{cam}.avi", sess / f"{cam}.jsonl"
            if not (video.is_file() and meta.is_file() and (sess / ".complete").is_file()):
                continue
            cap = cv2.VideoCapture(str(video))
            try:
                with meta.open() as f:
                    for k, line in enumerate(f):
                        if k >= max_frames:
                            break
                        ok, frame = cap.read()
                        if not ok:
                            break
                        if k % 3:  # every third frame: different gaze and head poses
                            continue
                        truth = json.loads(line).get("truth") or {}
                        corners = (truth.get("camera") or {}).get("eye_corners_px") or {}
                        gray = cv2.cvtColor(frame, cv2.COLOR_BGR2GRAY)
                        for eye in ("left", "right"):
                            if corners.get(eye) is None or float(truth.get("blink") or 0.0) > 0.3:
                                continue
                            n, t = np.asarray(corners[eye], dtype=np.float64)
                            axis = t - n
                            L = float(np.hypot(*axis))
                            if L < 4.0:
                                continue
                            ang = np.degrees(np.arctan2(axis[1], axis[0])) - (180.0 if axis[0] < 0 else 0.0)
                            c = 0.5 * (n + t)
                            M = cv2.getRotationMatrix2D((float(c[0]), float(c[1])), float(ang), PATCH_EYE_WIDTH_PX / L)
                            M[:, 2] += np.array([pw / 2.0, ph / 2.0]) - c
                            patch = cv2.warpAffine(gray, M, (pw, ph), flags=cv2.INTER_LINEAR,
                                                   borderMode=cv2.BORDER_REPLICATE)
                            patches.append(cv2.GaussianBlur(patch, (3, 3), 0))
            finally:
                cap.release()
    return patches


def test_real_twin_eye_patches():
    patches = twin_eye_patches(max_frames=30)
    if not patches:
        pytest.skip("no cached twin render under bench_cache (run bench/eye_centre.py --quick once)")
    assert len(patches) >= 20
    for p in patches:
        assert_same(p)
