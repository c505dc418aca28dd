"""Geometry and the camera model (core/geometry.py, core/camera.py)."""

import cv2
import numpy as np
import pytest

from gazetable.core.camera import CameraModel
from gazetable.core.geometry import (Pose, angle_between_deg, direction_from_yaw_pitch, look_at,
                                     ray_point_distance, rotation_about, rotation_angle_deg, yaw_pitch_deg)


def test_pose_compose_inverse_and_apply():
    rng = np.random.default_rng(0)
    a = Pose.from_rvec(rng.normal(size=3), rng.normal(size=3) * 100)
    b = Pose.from_rvec(rng.normal(size=3), rng.normal(size=3) * 100)
    p = rng.normal(size=(10, 3)) * 500
    np.testing.assert_allclose((a @ b).apply(p), a.apply(b.apply(p)), atol=1e-9)
    np.testing.assert_allclose(a.inverse().apply(a.apply(p)), p, atol=1e-9)
    np.testing.assert_allclose(Pose.from_matrix(a.matrix()).R, a.R)
    np.testing.assert_allclose(Pose.from_rvec(a.rvec(), a.t).R, a.R, atol=1e-12)


def test_look_at_points_the_optical_axis_at_the_target():
    pose = look_at(np.array([100.0, 200.0, 50.0]), np.array([-650.0, 0.0, 300.0]))
    target_cam = pose.inverse().apply(np.array([-650.0, 0.0, 300.0]))
    assert target_cam[0] == pytest.approx(0, abs=1e-9) and target_cam[1] == pytest.approx(0, abs=1e-9)
    assert target_cam[2] > 0
    assert np.linalg.det(pose.R) == pytest.approx(1.0)
    up_in_cam = pose.inverse().rotate(np.array([0.0, 0.0, 1.0]))
    assert up_in_cam[1] < 0  # image y points down, so table up is negative y


def test_angles():
    assert angle_between_deg(np.array([1, 0, 0]), np.array([0, 1, 0])) == pytest.approx(90)
    assert angle_between_deg(np.array([1, 0, 0]), np.array([1, 1e-9, 0])) == pytest.approx(0, abs=1e-6)
    d = direction_from_yaw_pitch(np.array([30.0, -120.0]), np.array([10.0, -45.0]))
    y, p = yaw_pitch_deg(d)
    np.testing.assert_allclose(y, [30, -120])
    np.testing.assert_allclose(p, [10, -45])
    R1 = rotation_about(np.array([0, 0, 1.0]), 10)
    assert rotation_angle_deg(np.eye(3), R1) == pytest.approx(10)


def test_ray_point_distance():
    a, l = ray_point_distance(np.zeros(3), np.array([2.0, 0, 0]), np.array([[5.0, 3.0, 4.0], [-1.0, 0, 0]]))
    np.testing.assert_allclose(a, [5, -1])
    np.testing.assert_allclose(l, [5, 0])


def test_projection_matches_opencv_with_distortion():
    cam = CameraModel.from_fov(1280, 720, 70, dist=(-0.06, 0.02, 0.001, -0.0005, 0.0))
    rng = np.random.default_rng(1)
    pts = np.column_stack([rng.uniform(-300, 300, 50), rng.uniform(-200, 200, 50), rng.uniform(400, 900, 50)])
    uv, ok = cam.project(pts)
    ref, _ = cv2.projectPoints(pts, np.zeros(3), np.zeros(3), cam.K, cam.D)
    assert ok.all()
    np.testing.assert_allclose(uv, ref.reshape(-1, 2), atol=1e-6)


def test_pixel_rays_invert_projection():
    cam = CameraModel.from_fov(1280, 720, 70, dist=(-0.06, 0.02, 0.0, 0.0, 0.0))
    pts = np.array([[100.0, -50.0, 600.0], [-250.0, 150.0, 500.0]])
    uv, _ = cam.project(pts)
    rays = cam.pixel_rays(uv)
    np.testing.assert_allclose(rays, pts / np.linalg.norm(pts, axis=1, keepdims=True), atol=1e-7)


def test_backproject_depth_recovers_points():
    cam = CameraModel.from_fov(64, 40, 72)
    depth = np.zeros((40, 64), np.uint16)
    depth[10, 20] = 1000
    pts, idx = cam.backproject_depth(depth)
    assert idx.tolist() == [[10, 20]]
    uv, _ = cam.project(pts)
    np.testing.assert_allclose(uv, [[20, 10]], atol=1e-9)
    assert pts[0, 2] == 1000


def test_backproject_depth_with_distortion_and_stride_reprojects_to_its_pixels():
    # the normalised grid is cached per (camera, shape, stride): two strides and two cameras in a
    # row must each land on their own pixels, distortion undone
    rng = np.random.default_rng(3)
    for dist in ((0.0,) * 5, (-0.08, 0.03, 0.001, -0.0005, 0.0)):
        cam = CameraModel.from_fov(160, 100, 72, dist=dist)
        depth = rng.integers(400, 1500, (100, 160)).astype(np.uint16)
        depth[rng.random((100, 160)) < 0.3] = 0
        for stride in (1, 3):
            pts, idx = cam.backproject_depth(depth, stride=stride)
            assert len(pts) == np.count_nonzero(depth[::stride, ::stride])
            uv, ok = cam.project(pts)
            assert ok.all()
            np.testing.assert_allclose(uv, idx[:, ::-1], atol=1e-6)
            np.testing.assert_array_equal(pts[:, 2], depth[idx[:, 0], idx[:, 1]])


def test_behind_camera_is_flagged():
    cam = CameraModel.from_fov(640, 400, 72)
    _, ok = cam.project(np.array([[0.0, 0.0, -100.0], [0.0, 0.0, 100.0]]))
    assert ok.tolist() == [False, True]
