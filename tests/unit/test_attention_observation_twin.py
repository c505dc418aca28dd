"""The observation-level twin (issue 3 item 8): noise model, layouts, box scene."""

from __future__ import annotations

import json

import numpy as np
import pytest

from gazetable.core.rig import default_rig
from gazetable.drivers.twin.observation import Box, BoxScene, NoiseModel, ObservationTwin

RIG = default_rig()


def _errors_deg(twin: ObservationTwin, target: np.ndarray, n: int) -> tuple[np.ndarray, np.ndarray]:
    d = twin.noisy_directions(np.repeat(target[None], n, axis=0))
    true = (target - twin.eye_mm) / np.linalg.norm(target - twin.eye_mm)
    yaw = np.degrees(np.arctan2(d[:, 1], d[:, 0]) - np.arctan2(true[1], true[0]))
    pit = np.degrees(np.arcsin(d[:, 2]) - np.arcsin(true[2]))
    return yaw, pit


def test_noise_is_gaussian_with_sigma_125_mae_growing_with_yaw():
    twin = ObservationTwin(RIG, seed=3)
    ahead = twin.eye_mm + np.array([500.0, 0.0, -300.0])
    yaw, pit = _errors_deg(twin, ahead, 20000)
    assert np.std(yaw) == pytest.approx(1.25 * 4.21, rel=0.05)
    assert np.std(pit) == pytest.approx(1.25 * 5.90, rel=0.05)
    assert np.mean(np.abs(yaw)) == pytest.approx(1.25 * 4.21 * np.sqrt(2 / np.pi), rel=0.05)
    side = twin.eye_mm + 500.0 * np.array([np.cos(np.radians(30)), np.sin(np.radians(30)), 0.0]) + [0, 0, -300.0]
    yaw30, _ = _errors_deg(twin, side, 20000)
    assert np.std(yaw30) == pytest.approx(1.25 * 8.28, rel=0.05)
    h45, v45 = NoiseModel().sigma_deg(45.0)
    assert float(h45) == pytest.approx(1.25 * 11.07) and float(v45) == pytest.approx(1.25 * 18.24)


def test_same_seed_same_rays_and_a_gaze_ray_is_well_formed():
    a = ObservationTwin(RIG, seed=7).gaze_at(np.array([0.0, 100.0, 30.0]), 5)
    b = ObservationTwin(RIG, seed=7).gaze_at(np.array([0.0, 100.0, 30.0]), 5)
    assert a == b and a.t_ns == 5 and np.linalg.norm(a.direction) == pytest.approx(1.0)
    assert GazeRayRoundTrip(a)


def GazeRayRoundTrip(ray) -> bool:  # noqa: N802 - tiny helper
    return type(ray).from_dict(ray.to_dict()) == ray


def test_layout_is_ten_objects_10cm_apart_half_a_metre_away():
    twin = ObservationTwin(RIG, seed=0)
    objs = twin.layout(10)
    c = np.array([o.centroid_mm for o in objs])
    dist = np.linalg.norm(c - twin.eye_mm, axis=1)
    assert len(objs) == 10 and np.all(np.abs(dist - 500) < 120)
    nn = np.sort(np.linalg.norm(c[:, None, :2] - c[None, :, :2], axis=2), axis=1)[:, 1]
    assert np.all((nn > 80) & (nn < 130))


def test_measured_noise_model_file(tmp_path):
    p = tmp_path / "own.json"
    p.write_text(json.dumps({"yaw_deg": [0, 30], "mae_h_deg": [2, 4], "mae_v_deg": [3, 6], "name": "own"}))
    m = NoiseModel.from_json(p)
    assert m.name == "own" and float(m.sigma_deg(15)[0]) == pytest.approx(1.25 * 3)
    p.write_text(json.dumps({"yaw_deg": [0, 30], "mae_h_deg": [2]}))
    with pytest.raises(ValueError, match="own.json"):
        NoiseModel.from_json(p)


def test_box_scene_id_buffer_matches_the_projection():
    top = RIG.sensor("oak_table")
    box = Box(4, (100.0, -50.0, 40.0), (80.0, 80.0, 80.0), (0, 0, 255))
    img, depth, ids = BoxScene([box]).render(top.camera, top.T_table_sensor)
    uv, _ = top.camera.project(top.T_table_sensor.inverse().apply(np.array([[100.0, -50.0, 80.0]])))
    u, v = np.round(uv[0]).astype(int)
    assert ids[v, u] == 4 and tuple(img[v, u]) == (0, 0, 255)
    cam_z = top.T_table_sensor.inverse().apply(np.array([[100.0, -50.0, 80.0]]))[0, 2]
    assert abs(int(depth[v, u]) - cam_z) < 3
    assert (ids == 0).sum() > 10000  # the table
