"""Seed 002 Eq. (2) model and its robust fit (calibration/gaze_model.py)."""

from __future__ import annotations

import math

import numpy as np
import pytest

from gazetable.calibration.gaze_model import (DEFAULT_PARAMS, GazeModelError, GazeModelParams, GazeSample,
                                              angles_from_head_direction, angular_error_deg, eye_features,
                                              fit_gaze_model, head_direction_from_angles, predict_angles_deg)

TRUE = GazeModelParams(a0=3.1, a1=0.045, b0=2.2, b1=-0.02)


def _samples(params: GazeModelParams, rng: np.random.Generator, *, n_targets: int = 9,
             noise: float = 0.0) -> list[GazeSample]:
    """Invert Eq. (2) for a 3x3 grid of targets, both eyes, with feature noise."""
    out = []
    grid = [(t, d) for t in np.linspace(-20, 20, 3) for d in np.linspace(-15, 15, 3)][:n_targets]
    for theta, delta in grid:
        for eye, sign in (("left", 1.0), ("right", -1.0)):
            h = math.tan(math.radians(sign * theta)) / params.a0 + params.a1 + rng.normal(0, noise)
            v = math.tan(math.radians(delta)) / params.b0 + params.b1 + rng.normal(0, noise)
            out.append(GazeSample(h, v, theta, delta, eye))
    return out


def test_fit_recovers_parameters_exactly_without_noise():
    params, residual = fit_gaze_model(_samples(TRUE, np.random.default_rng(0)))
    assert params.calibrated and params.n_samples == 18
    assert residual < 1e-3
    np.testing.assert_allclose([params.a0, params.a1, params.b0, params.b1], [3.1, 0.045, 2.2, -0.02], atol=1e-4)


def test_fit_is_robust_to_an_outlier_and_reports_residual_in_degrees():
    rng = np.random.default_rng(1)
    s = _samples(TRUE, rng, noise=0.003)
    s[3] = GazeSample(0.4, -0.3, s[3].theta_deg, s[3].delta_deg, s[3].eye)  # a blink frame mislabelled
    params, residual = fit_gaze_model(s)
    assert abs(params.a0 - 3.1) < 0.25 and abs(params.b0 - 2.2) < 0.25
    err = angular_error_deg(params, s)
    assert np.median(err) < 1.0  # the good samples fit well ...
    assert err[3] > 10.0  # ... and the outlier is not absorbed
    assert residual == pytest.approx(float(np.sqrt(np.mean(err ** 2))), rel=1e-6)


def test_fit_drops_nan_and_refuses_too_few_or_degenerate_samples():
    s = _samples(TRUE, np.random.default_rng(2))
    s.append(GazeSample(math.nan, 0.0, 0.0, 0.0, "left"))
    params, _ = fit_gaze_model(s)
    assert params.n_samples == 18
    with pytest.raises(GazeModelError, match="usable"):
        fit_gaze_model(s[:2])
    with pytest.raises(GazeModelError, match="do not vary"):
        fit_gaze_model([GazeSample(0.1, 0.1, 1.0, 1.0, "left")] * 6)
    with pytest.raises(GazeModelError, match="eye"):
        fit_gaze_model([GazeSample(0.1, 0.1, 1.0, 1.0, "middle")] * 6)  # type: ignore[arg-type]


def test_eye_features_are_roll_and_scale_invariant_and_mirror_between_eyes():
    # Left eye of an upright face: nasal at image left, temporal at image right; pupil up-temporal.
    h, v, L = eye_features([100, 50], [130, 50], [118, 47], eye="left")
    assert L == pytest.approx(30.0) and h == pytest.approx(3 / 30) and v == pytest.approx(3 / 30)
    # Right eye mirrored: temporal at image left; pupil up-temporal gives the same features.
    h2, v2, _ = eye_features([70, 50], [40, 50], [52, 47], eye="right")
    assert (h2, v2) == pytest.approx((h, v))
    # Rotate the whole left eye by 30 deg and scale by 2: features unchanged.
    c = np.cos(np.radians(30)); s_ = np.sin(np.radians(30))
    R = np.array([[c, -s_], [s_, c]]) * 2.0
    pts = [R @ np.array(p, float) for p in ([100, 50], [130, 50], [118, 47])]
    h3, v3, L3 = eye_features(*pts, eye="left")
    assert (h3, v3) == pytest.approx((h, v)) and L3 == pytest.approx(60.0)
    assert math.isnan(eye_features([1, 1], [1, 1], [2, 2], eye="left")[0])


def test_default_params_predict_plausible_angles_and_direction_round_trip():
    p = DEFAULT_PARAMS
    th, de = predict_angles_deg(p, np.array([p.a1, p.a1 + 0.17]), np.array([p.b1, p.b1 + 0.1]), "left")
    assert th[0] == pytest.approx(0.0) and de[0] == pytest.approx(0.0) and 20 < th[1] < 30 and 10 < de[1] < 20
    assert not p.calibrated and p.offsets("right") == (p.a1, p.b1)
    d = head_direction_from_angles(np.array([10.0, -25.0]), np.array([5.0, -12.0]))
    assert np.allclose(np.linalg.norm(d, axis=-1), 1.0) and d[0, 1] > 0 and d[1, 2] < 0
    t2, d2 = angles_from_head_direction(d)
    np.testing.assert_allclose(t2, [10.0, -25.0]) and np.testing.assert_allclose(d2, [5.0, -12.0])


def test_params_round_trip_and_bad_stored_values_name_the_field():
    p = GazeModelParams(2.0, 0.01, 2.5, 0.0, calibrated=True, residual_deg=1.5, n_samples=18)
    assert GazeModelParams.from_dict(p.to_dict()) == p
    with pytest.raises(GazeModelError, match=r"gaze_model\.b0"):
        GazeModelParams.from_dict({"a0": 1.0, "a1": 0.0, "b0": "x", "b1": 0.0})
    with pytest.raises(GazeModelError, match="gains must be positive"):
        GazeModelParams.from_dict({"a0": -1.0, "a1": 0.0, "b0": 1.0, "b1": 0.0})
    with pytest.raises(GazeModelError, match="expected an object"):
        GazeModelParams.from_dict([1, 2])


def test_per_eye_offsets_are_fitted_and_beat_the_shared_model_on_an_asymmetric_face():
    rng = np.random.default_rng(5)
    true = GazeModelParams(a0=2.5, a1=0.01, b0=3.0, b1=0.08, a1_right=0.09, b1_right=0.07)
    s = []
    for theta, delta in [(t, d) for t in (-18, -6, 6, 18) for d in (-12, 0, 12)]:
        for eye, sign in (("left", 1.0), ("right", -1.0)):
            a1, b1 = true.offsets(eye)
            s.append(GazeSample(math.tan(math.radians(sign * theta)) / true.a0 + a1 + rng.normal(0, 0.002),
                                math.tan(math.radians(delta)) / true.b0 + b1 + rng.normal(0, 0.002),
                                theta, delta, eye))
    params, residual = fit_gaze_model(s)
    assert params.a1_right == pytest.approx(0.09, abs=0.01) and params.a1 == pytest.approx(0.01, abs=0.01)
    assert params.b1_right == pytest.approx(0.07, abs=0.01)
    _, shared = fit_gaze_model(s, per_eye_offsets=False)
    assert residual < 1.0 < shared
    assert GazeModelParams.from_dict(params.to_dict()) == params
    # Only one eye seen: no right-eye offsets are invented.
    one, _ = fit_gaze_model([x for x in s if x.eye == "left"])
    assert one.a1_right is None and one.offsets("right") == (one.a1, one.b1)


def test_fit_keeps_gains_and_offsets_anatomical_when_a_feature_does_not_follow_the_targets():
    rng = np.random.default_rng(5)
    s = [GazeSample(x.h, 0.3 + rng.normal(0, 0.01), x.theta_deg, x.delta_deg, x.eye) for x in _samples(TRUE, rng)]
    params, _ = fit_gaze_model(s)
    assert abs(params.a0 - 3.1) < 0.05  # the horizontal still fits
    assert params.b0 >= 1.0 and abs(params.b1) <= 0.5 and abs(params.offsets("right")[1]) <= 0.5


def test_gain_prior_holds_an_axis_the_targets_barely_span():
    """Targets spread 40 deg horizontally but only 6 deg vertically (noisy features): the vertical
    gain is not identifiable, and without the prior it runs to a bound; with it, it stays near the
    anatomical default, while the well-spread horizontal gain is fitted as before."""
    from gazetable.calibration.gaze_model import DEFAULT_B0, GAIN_RANGE

    rng = np.random.default_rng(5)
    true = GazeModelParams(a0=3.1, a1=0.045, b0=3.0, b1=0.10)
    out = []
    for theta in np.linspace(-20, 20, 5):
        for delta in (-23.0, -20.0, -17.0):
            for eye, sign in (("left", 1.0), ("right", -1.0)):
                h = math.tan(math.radians(sign * theta)) / true.a0 + true.a1 + rng.normal(0, 0.01)
                v = math.tan(math.radians(delta)) / true.b0 + true.b1 + rng.normal(0, 0.04)
                out.append(GazeSample(h, v, theta, delta, eye))
    free, _ = fit_gaze_model(out, gain_prior_deg=0.0)
    held, _ = fit_gaze_model(out)
    assert free.b0 < GAIN_RANGE[0] + 0.3  # noise in v, no spread in delta: the gain collapses
    assert held.b0 > 2.0 and abs(held.b0 - DEFAULT_B0) < 0.8  # the noise still pulls it down a little
    assert abs(held.a0 - free.a0) < 0.05 and abs(held.a0 - 3.1) < 0.3
