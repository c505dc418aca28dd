"""The wizard's gaze procedure carries the 3D eye-model inputs into the fit (issue 7 item 6)."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from gazetable.calibration.errors import CalibrationError
from gazetable.calibration.eye_model import EyeModelParams, visual_axes_head
from gazetable.calibration.gaze_model import GazeModelParams, angles_from_head_direction
from gazetable.calibration.gaze_procedure import (TargetRecording, calibrate_gaze, default_gaze_targets,
                                                  features_from_angles)
from gazetable.core.rig import default_rig

EQ2 = GazeModelParams(2.2, 0.05, 2.9, -0.02)
EYE = EyeModelParams(centre_left_mm=(-11.0, 0.6, 2.5), centre_right_mm=(-10.2, -0.4, 0.8), pupil_radius_mm=11.8,
                     kappa_left_deg=(3.2, 1.0), kappa_right_deg=(2.5, 0.5))
SIDES = ("left", "right")


def _eye_geometry(theta_deg: float, delta_deg: float, rng: np.random.Generator, *, pupil_noise_mm: float
                  ) -> tuple[np.ndarray, np.ndarray]:
    """(anchor (2, 3), ray (2, 3)) of both eyes of a face 600 mm in front of the camera (head axes)."""
    anchors, rays = [], []
    for eye, y in zip(SIDES, (27.5, -27.5)):
        anchor = np.array([-600.0, y, 0.0])
        centre = np.array(EYE.centre_left_mm if eye == "left" else EYE.centre_right_mm)
        k = np.array(EYE.kappa_left_deg if eye == "left" else EYE.kappa_right_deg)
        sign = 1.0 if eye == "left" else -1.0
        th, de = np.radians(theta_deg - sign * k[0]), np.radians(delta_deg - k[1])  # optical = visual - kappa
        o = np.array([np.cos(de) * np.cos(th), np.cos(de) * np.sin(th), np.sin(de)])
        pupil = anchor + centre + EYE.pupil_radius_mm * o + rng.normal(0.0, pupil_noise_mm, 3)
        anchors.append(anchor)
        rays.append(pupil / np.linalg.norm(pupil))
    return np.array(anchors), np.array(rays)


def _recording(tid: str, target: np.ndarray, eye_mm: np.ndarray, rng: np.random.Generator, *, geometry: bool = True,
               n: int = 45) -> TargetRecording:
    """A child fixating ``target`` for 1.5 s at 30 fps; the head frame is the table's."""
    d = target - eye_mm
    th, de = (float(a) for a in angles_from_head_direction(d))
    # The eye model's angles are azimuth/elevation of the unit direction.
    u = d / np.linalg.norm(d)
    az, el = np.degrees(np.arctan2(u[1], u[0])), np.degrees(np.arcsin(u[2]))
    h, v = np.zeros((n, 2)), np.zeros((n, 2))
    anchors, rays = np.zeros((n, 2, 3)), np.zeros((n, 2, 3))
    for k, eye in enumerate(SIDES):
        hk, vk = features_from_angles(EQ2, np.full(n, th), np.full(n, de), eye=eye)
        h[:, k], v[:, k] = hk + rng.normal(0, 0.01, n), vk + rng.normal(0, 0.01, n)
    for i in range(n):
        anchors[i], rays[i] = _eye_geometry(az, el, rng, pupil_noise_mm=0.2)
    t_ns = (np.arange(n) * 1e9 / 30).astype(np.int64)
    return TargetRecording(tid, target, t_ns, h, v, np.repeat(eye_mm[None], n, axis=0),
                           np.repeat(np.eye(3)[None], n, axis=0), anchors if geometry else None,
                           rays if geometry else None)


def _recordings(*, geometry: bool = True) -> list[TargetRecording]:
    rig = default_rig()
    rng = np.random.default_rng(3)
    return [_recording(tid, np.asarray(p, float), rig.child_eye_mm, rng, geometry=geometry)
            for tid, p in default_gaze_targets(rig).items()]


def test_recordings_with_3d_inputs_fit_the_eye_model_too() -> None:
    res = calibrate_gaze(_recordings(), child="C03")
    assert res.params.eye3d is not None
    assert all(s.anchor_head_mm is not None and s.ray_head is not None for s in res.samples)
    # The fixation's median ray is a unit vector and the anchor the eye's (noise-free here).
    s = res.samples[0]
    assert np.linalg.norm(s.ray_head) == pytest.approx(1.0, abs=1e-9)
    assert s.anchor_head_mm == pytest.approx((-600.0, 27.5 if s.eye == "left" else -27.5, 0.0))
    # The fitted eye model alone predicts a held-out direction to well under a degree.
    rng = np.random.default_rng(9)
    a, r = _eye_geometry(12.0, -28.0, rng, pupil_noise_mm=0.0)
    pred = visual_axes_head(res.params.eye3d, a, r, np.array(SIDES))
    truth = np.array([np.cos(np.radians(-28.0)) * np.cos(np.radians(12.0)),
                      np.cos(np.radians(-28.0)) * np.sin(np.radians(12.0)), np.sin(np.radians(-28.0))])
    err = np.degrees(np.arccos(np.clip(pred @ truth, -1, 1)))
    assert err.max() < 1.0


def test_recordings_without_3d_inputs_fit_eq2_alone() -> None:
    res = calibrate_gaze(_recordings(geometry=False), child="C04")
    assert res.params.eye3d is None
    assert all(s.anchor_head_mm is None for s in res.samples)
    assert res.params.a0 == pytest.approx(EQ2.a0, rel=0.1) and res.params.b0 == pytest.approx(EQ2.b0, rel=0.1)


def test_3d_arrays_of_the_wrong_shape_are_named() -> None:
    rec = _recordings()[0]
    bad = dataclasses.replace(rec, ray_head=rec.ray_head[:, 0])
    with pytest.raises(CalibrationError, match="3D eye arrays"):
        calibrate_gaze([bad] * 9, child="C05")


def test_recordings_keep_their_3d_inputs_on_disk(tmp_path) -> None:
    from gazetable.calibration.images import load_gaze_recordings, save_gaze_recording

    with_geo, without = _recordings()[0], _recordings(geometry=False)[1]
    save_gaze_recording(tmp_path, with_geo)
    save_gaze_recording(tmp_path, without)
    loaded = {r.target_id: r for r in load_gaze_recordings(tmp_path)}
    np.testing.assert_array_equal(loaded[with_geo.target_id].anchor_head_mm, with_geo.anchor_head_mm)
    np.testing.assert_array_equal(loaded[with_geo.target_id].ray_head, with_geo.ray_head)
    assert loaded[without.target_id].anchor_head_mm is None and loaded[without.target_id].ray_head is None
