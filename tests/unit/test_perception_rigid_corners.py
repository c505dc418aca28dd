"""Rigid-neighbour placement of the eye corners (features.rigid_corners_px)."""

from __future__ import annotations

import dataclasses

import numpy as np

from gazetable.core.geometry import Pose
from gazetable.core.rig import default_rig
from gazetable.core.types import FaceObservation
from gazetable.service.perception.face_model import EYE_CORNERS
from gazetable.service.perception.features import (RIGID_BRIDGE, RIGID_BROW, RIGID_CHEEK, eye_feature_list,
                                                   rigid_corners_px)

RIG = default_rig()
CAM = "face_centre"


def _mesh(rng: np.random.Generator) -> np.ndarray:
    """A face-sized point cloud (head frame, mm) with eye corners where a child's are."""
    m = rng.uniform([-20, -70, -90], [20, 70, 60], size=(478, 3))
    m[EYE_CORNERS] = [[[2.6, 16.0, 0.0], [-2.6, 39.0, 0.0]], [[2.6, -16.0, 0.0], [-2.6, -39.0, 0.0]]]
    return m


def _obs(mesh: np.ndarray, *, pose_error_mm: np.ndarray, corner_slide_px: float) -> tuple[FaceObservation, np.ndarray]:
    """Landmarks = the mesh seen through the true pose; the observation's pose is off by
    ``pose_error_mm`` and the corner landmarks slid down by ``corner_slide_px`` (as with the lids)."""
    spec = RIG.sensor(CAM)
    c, s = np.cos(np.radians(8.0)), np.sin(np.radians(8.0))  # head frame x fwd, y left, z up; yaw 8 deg
    T_table_head = Pose(np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]]), RIG.child_eye_mm)
    T_cam_head = spec.T_table_sensor.inverse() @ T_table_head
    uv, _ = spec.camera.project(T_cam_head.apply(mesh))
    true_corners = uv[EYE_CORNERS].copy()
    lm = uv.copy()
    lm[EYE_CORNERS.reshape(-1)] += np.array([0.0, corner_slide_px])
    obs = FaceObservation(sensor_id=CAM, t_ns=0, bbox_px=(0, 0, 1, 1), landmarks_px=lm, head_R_cam=T_cam_head.R,
                          head_t_cam_mm=T_cam_head.t + pose_error_mm, quality=1.0, iris_centres_px=lm[[473, 468]],
                          eye_centres_px=lm[[473, 468]], eye_corners_px=lm[EYE_CORNERS].copy())
    return obs, true_corners


def test_rigid_neighbours_undo_a_vertical_slide_despite_a_pose_error() -> None:
    mesh = _mesh(np.random.default_rng(1))
    cam = RIG.sensor(CAM).camera
    obs, true_corners = _obs(mesh, pose_error_mm=np.array([3.0, -2.0, 15.0]), corner_slide_px=2.5)
    for e in range(2):
        fixed = rigid_corners_px(obs, cam, mesh, eye_index=e)
        slid = obs.landmarks_px[EYE_CORNERS[e]]
        # Across the corner line the midpoint is back within a fraction of the 2.5 px slide; the
        # pose error alone (mm) would be pixels off, so it is the neighbours' residual that places it.
        u = (slid[1] - slid[0]) / np.linalg.norm(slid[1] - slid[0])
        up = np.array([-u[1], u[0]])
        across = lambda c: float((c.mean(axis=0) - true_corners[e].mean(axis=0)) @ up)  # noqa: E731
        pose_only = cam.project(mesh[EYE_CORNERS[e]] @ obs.head_R_cam.T + obs.head_t_cam_mm)[0]
        assert abs(across(fixed)) < 0.5  # a 15 mm depth error scales the neighbours' offsets ~2 %
        assert abs(across(slid)) > 2.0 and abs(across(pose_only)) > 4 * abs(across(fixed))
        # Only moved across the corner line: the corner-to-corner vector is the landmarks'.
        assert np.allclose(fixed[1] - fixed[0], slid[1] - slid[0])


def test_neighbours_that_disagree_leave_the_landmarks() -> None:
    mesh = _mesh(np.random.default_rng(2))
    cam = RIG.sensor(CAM).camera
    obs, _ = _obs(mesh, pose_error_mm=np.zeros(3), corner_slide_px=0.0)
    lm = obs.landmarks_px.copy()
    idx = list(RIGID_BRIDGE + RIGID_CHEEK[0] + RIGID_BROW[0])
    lm[idx] = lm[idx].mean(axis=0)  # all neighbours on one pixel: not a rigid patch
    bad = dataclasses.replace(obs, landmarks_px=lm)
    assert np.array_equal(rigid_corners_px(bad, cam, mesh, eye_index=0), lm[EYE_CORNERS[0]])


def test_the_mesh_changes_only_the_vertical_feature() -> None:
    mesh = _mesh(np.random.default_rng(4))
    cam = RIG.sensor(CAM).camera
    obs, _ = _obs(mesh, pose_error_mm=np.zeros(3), corner_slide_px=3.0)
    plain = {f.eye: f for f in eye_feature_list(obs, camera=cam)}
    rigid = {f.eye: f for f in eye_feature_list(obs, camera=cam, mesh_mm=mesh)}
    for side in ("left", "right"):
        assert rigid[side].h == plain[side].h
        # The slide (3 px down) made the pupil look higher against the corners; undone here.
        assert rigid[side].v < plain[side].v - 0.05
