"""The 3D eye model (calibration/eye_model.py) and its use beside Eq. (2) in the gaze fit."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from gazetable.calibration.eye_model import (DEFAULT_EYE_MODEL, EyeModelError, EyeModelParams, fit_eye_model,
                                             visual_axes_head)
from gazetable.calibration.gaze_model import (DEFAULT_PARAMS, GazeModelError, GazeModelParams, GazeSample,
                                              fit_gaze_model, predict_head_directions)

TRUE = EyeModelParams(centre_left_mm=(-11.0, 0.6, 2.5), centre_right_mm=(-10.2, -0.4, 0.8), pupil_radius_mm=11.8,
                      kappa_left_deg=(3.2, 1.0), kappa_right_deg=(2.5, 0.5))


def _eye_samples(params: EyeModelParams, angles_deg: list[tuple[float, float]], rng: np.random.Generator,
                 *, pupil_noise_mm: float = 0.0) -> tuple[np.ndarray, ...]:
    """Exact (anchor, ray, eye, visual axis) for a face 600 mm in front of the camera."""
    anchors, rays, eyes, axes = [], [], [], []
    for theta, delta in angles_deg:
        for eye, y in (("left", 27.5), ("right", -27.5)):
            anchor = np.array([-600.0, y + rng.normal(0, 20), rng.normal(0, 20)])
            centre = np.array(params.centre_left_mm if eye == "left" else params.centre_right_mm)
            k = np.array(params.kappa_left_deg if eye == "left" else params.kappa_right_deg)
            sign = 1.0 if eye == "left" else -1.0
            # The optical axis is the visual axis without kappa (temporal per eye).
            th_o, de_o = np.radians(theta - sign * k[0]), np.radians(delta - k[1])
            o = np.array([np.cos(de_o) * np.cos(th_o), np.cos(de_o) * np.sin(th_o), np.sin(de_o)])
            pupil = anchor + centre + params.pupil_radius_mm * o + rng.normal(0, pupil_noise_mm, 3)
            anchors.append(anchor)
            rays.append(pupil / np.linalg.norm(pupil))
            eyes.append(eye)
            t, d = np.radians(theta), np.radians(delta)  # the model's angles: azimuth, elevation
            axes.append(np.array([np.cos(d) * np.cos(t), np.cos(d) * np.sin(t), np.sin(d)]))
    return np.array(anchors), np.array(rays), np.array(eyes), np.array(axes)


def _err_deg(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    return np.degrees(np.arccos(np.clip(np.sum(a * b, axis=1), -1, 1)))


GRID = [(t, d) for t in (-20.0, 0.0, 20.0) for d in (-25.0, -10.0, 5.0)]
HELD_OUT = [(-12.0, -30.0), (8.0, -18.0), (27.0, 0.0), (-27.0, 10.0)]


def test_fit_on_nine_targets_predicts_held_out_targets():
    rng = np.random.default_rng(0)
    a, r, e, v = _eye_samples(TRUE, GRID, rng)
    params, rms = fit_eye_model(a, r, e, v)
    assert rms < 0.3
    a2, r2, e2, v2 = _eye_samples(TRUE, HELD_OUT, rng)
    fitted = _err_deg(visual_axes_head(params, a2, r2, e2), v2)
    default = _err_deg(visual_axes_head(DEFAULT_EYE_MODEL, a2, r2, e2), v2)
    assert fitted.max() < 0.6
    assert default.mean() > 3.0 * fitted.mean()  # the fit, not the prior, does the work


def test_true_parameters_are_exact_and_pupil_noise_degrades_gracefully():
    rng = np.random.default_rng(1)
    a, r, e, v = _eye_samples(TRUE, HELD_OUT, rng)
    assert _err_deg(visual_axes_head(TRUE, a, r, e), v).max() < 1e-6
    a, r, e, v = _eye_samples(TRUE, GRID * 4, rng, pupil_noise_mm=0.2)
    params, rms = fit_eye_model(a, r, e, v)
    assert 0.3 < rms < 3.0  # 0.2 mm of pupil noise is ~1 deg at an 11.8 mm radius


def test_bad_inputs_and_stored_values_name_the_field():
    with pytest.raises(EyeModelError, match="11 numbers"):
        EyeModelParams.from_list([1.0, 2.0])
    with pytest.raises(EyeModelError, match=r"\[6\] \(pupil radius\)"):
        EyeModelParams.from_list([0.0] * 11)
    with pytest.raises(EyeModelError, match="eye"):
        visual_axes_head(TRUE, np.zeros((1, 3)), np.ones((1, 3)), np.array(["middle"]))
    with pytest.raises(EyeModelError, match="usable"):
        fit_eye_model(np.full((3, 3), np.nan), np.ones((3, 3)), np.array(["left"] * 3), np.ones((3, 3)))
    with pytest.raises(GazeModelError, match=r"gaze_model\.eye3d"):
        GazeModelParams.from_dict({"a0": 2.8, "a1": 0.05, "b0": 3.0, "b1": 0.1, "eye3d": [1, 2, 3]})
    with pytest.raises(GazeModelError, match="eye3d_weight"):
        GazeModelParams.from_dict({"a0": 2.8, "a1": 0.05, "b0": 3.0, "b1": 0.1, "eye3d_weight": 2})


def test_gaze_fit_adds_the_eye_model_only_with_geometry_and_round_trips():
    rng = np.random.default_rng(2)
    a, r, e, v = _eye_samples(TRUE, GRID, rng)
    th = np.degrees(np.arctan2(v[:, 1], v[:, 0]))
    de = np.degrees(np.arctan2(v[:, 2], v[:, 0]))
    # Eq. (2) features consistent with the angles (tan = a0 (h - a1)) so both parts fit.
    sign = np.where(e == "left", 1.0, -1.0)
    h = np.tan(np.radians(sign * th)) / 2.8 + 0.05
    vv = np.tan(np.radians(de)) / 3.0 + 0.1
    geo = [GazeSample(float(h[i]), float(vv[i]), float(th[i]), float(de[i]), str(e[i]),
                      anchor_head_mm=tuple(a[i]), ray_head=tuple(r[i])) for i in range(len(a))]
    params, residual = fit_gaze_model(geo)
    assert params.eye3d is not None and residual < 0.5
    back = GazeModelParams.from_dict(params.to_dict())
    assert back.eye3d == params.eye3d and back.eye3d_weight == params.eye3d_weight
    d = predict_head_directions(back, h, vv, e, anchor_head_mm=a, ray_head=r)
    assert _err_deg(d, v).max() < 1.0
    plain, _ = fit_gaze_model([dataclasses.replace(s, anchor_head_mm=None, ray_head=None) for s in geo])
    assert plain.eye3d is None  # never a calibrated Eq. 2 beside an uncalibrated eye model
    assert GazeModelParams.from_dict({"a0": 2.8, "a1": 0.05, "b0": 3.0, "b1": 0.1}).eye3d is None
    assert DEFAULT_PARAMS.eye3d == DEFAULT_EYE_MODEL
