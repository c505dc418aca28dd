"""Gaze stage and Eq. (3) origin on observations projected exactly through the default rig."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from gazetable.calibration.gaze_model import (DEFAULT_PARAMS, eye_features, head_direction_from_angles,
                                              predict_angles_deg)
from gazetable.core.geometry import Pose, angle_between_deg, look_at, normalize
from gazetable.core.rig import default_rig
from gazetable.core.types import FaceObservation, Frame, FrameSet
from gazetable.service.perception.face_model import EYE_CORNERS
from gazetable.service.perception.features import PUPIL_PLANE_MM, calibration_samples, eye_feature_list
from gazetable.service.perception.gaze_stage import GazeStage
from gazetable.service.perception.origin import IRIS_DIAMETER_MM, depth_at_head, eq3_backproject, gaze_origin
from gazetable.service.stage import FrameContext

RIG = default_rig()
EQ2_ONLY = dataclasses.replace(DEFAULT_PARAMS, eye3d=None)  # these tests check Eq. (2) exactly
CAM = "face_centre"
HEAD_POS = RIG.child_eye_mm + np.array([10.0, -15.0, 5.0])
# (h, v) per eye: looking a bit to the child's left and down.
FEATURES = {"left": (0.12, -0.08), "right": (-0.04, -0.08)}


def head_pose_table(yaw_deg: float = 0.0) -> Pose:
    """The head at HEAD_POS facing +x turned by yaw (x fwd, y left, z up)."""
    c, s = np.cos(np.radians(yaw_deg)), np.sin(np.radians(yaw_deg))
    R = np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])
    return Pose(R, HEAD_POS.copy())


def make_obs(T_table_head: Pose, *, openness=(1.0, 1.0), iris=True, sensor=CAM, frontal=True) -> FaceObservation:
    """An exact observation; ``frontal``: FEATURES hold in the head frame (else in the image)."""
    spec = RIG.sensor(CAM)
    T_cam_head = spec.T_table_sensor.inverse() @ T_table_head
    cam = spec.camera
    # Corners in the head frame: eyes 27.5 mm either side, 26 mm wide.
    corners_h = np.array([[[0, 14.5, 0], [0, 40.5, 0]], [[0, -14.5, 0], [0, -40.5, 0]]], dtype=float)
    uv, _ = cam.project(T_cam_head.apply(corners_h.reshape(-1, 3)))
    corners = uv.reshape(2, 2, 2)
    pupils = np.zeros((2, 2))
    for e, side in enumerate(("left", "right")):
        if frontal:  # the pupil in the head frame, on the iris plane, then seen by the camera
            n3, t3 = corners_h[e]
            L3 = np.linalg.norm(t3 - n3)
            h, v = FEATURES[side]
            p3 = 0.5 * (n3 + t3) + L3 * (h * (t3 - n3) / L3 + v * np.array([0.0, 0.0, 1.0]))
            p3[0] = PUPIL_PLANE_MM
            pupils[e] = cam.project(T_cam_head.apply(p3[None]))[0][0]
            continue
        n, t = corners[e]
        L = np.linalg.norm(t - n)
        u = (t - n) / L
        up = np.array([u[1], -u[0]]) if side == "left" else np.array([-u[1], u[0]])
        h, v = FEATURES[side]
        pupils[e] = 0.5 * (n + t) + L * (h * u + v * up)
    lm = np.tile(cam.project(T_cam_head.t[None])[0], (478, 1))
    lm[EYE_CORNERS] = corners  # the corner landmarks where the corners are
    if iris:
        r_px = cam.fx * IRIS_DIAMETER_MM / 2 / T_cam_head.t[2]
        for centre, ring in ((pupils[0], [474, 475, 476, 477]), (pupils[1], [469, 470, 471, 472])):
            lm[ring] = centre + np.array([[r_px, 0], [0, r_px], [-r_px, 0], [0, -r_px]])
    return FaceObservation(sensor_id=sensor, t_ns=0, bbox_px=(0, 0, 1, 1), landmarks_px=lm,
                           head_R_cam=T_cam_head.R, head_t_cam_mm=T_cam_head.t, quality=1.0,
                           iris_centres_px=pupils.copy(), eye_centres_px=pupils.copy(), eye_corners_px=corners,
                           eye_openness=openness)


def expected_direction(T_table_head: Pose, obs: FaceObservation | None = None) -> np.ndarray:
    """Eq. (2) on FEATURES; with ``obs``, v is re-measured in the image (the stage's vertical)."""
    ds = []
    for e, (side, (h, v)) in enumerate(FEATURES.items()):
        if obs is not None:
            v = eye_features(obs.eye_corners_px[e, 0], obs.eye_corners_px[e, 1], obs.eye_centres_px[e], eye=side)[1]
        th, de = predict_angles_deg(EQ2_ONLY, np.array(h), np.array(v), side)
        ds.append(T_table_head.R @ head_direction_from_angles(th, de))
    return normalize(np.mean(ds, axis=0))


def oak_depth(plane_z_mm: float) -> Frame:
    cam = RIG.sensor("oak_child").camera
    return Frame("oak_child", 0, 0, np.zeros((cam.height, cam.width, 3), np.uint8),
                 np.full((cam.height, cam.width), plane_z_mm, np.uint16))


def run(stage: GazeStage, obs: FaceObservation | None, t_ns: int, frames: dict | None = None) -> FrameContext:
    frames = dict(frames or {})
    frames.setdefault(CAM, Frame(CAM, 0, t_ns, np.zeros((720, 1280, 3), np.uint8)))
    fs = FrameSet(0, t_ns, frames)
    ctx = FrameContext(fs, RIG)
    if obs is not None:
        ctx.faces[obs.sensor_id] = obs
        ctx.selected_sensor = obs.sensor_id
    else:
        ctx.selection_reason = "no face in any camera"
    stage.process(fs, ctx)
    return ctx


@pytest.mark.parametrize("yaw,frontal", [(0.0, True), (20.0, True), (-30.0, True), (20.0, False)])
def test_direction_is_the_model_rotated_through_head_pose_and_rig(yaw, frontal):
    T = head_pose_table(yaw)
    obs = make_obs(T, frontal=frontal)
    ctx = run(GazeStage(RIG, params=EQ2_ONLY, filter_on=False, frontalise=frontal), obs, 1)
    g = ctx.gaze
    assert g.source == "face" and g.sensor_id == CAM and "2 eye(s)" in g.reason
    assert angle_between_deg(np.array(g.direction), expected_direction(T, obs if frontal else None)) < 0.05
    assert abs(g.head_yaw_deg - yaw) < 1e-6


def test_origin_from_depth_iris_and_head_pose_in_that_order():
    T = head_pose_table(10.0)
    obs = make_obs(T)
    spec = RIG.sensor("oak_child")
    z_oak = spec.T_table_sensor.inverse().apply(HEAD_POS)[2]
    cam = RIG.sensor(CAM).camera
    o_depth = gaze_origin(obs, RIG, depth_frame=oak_depth(z_oak - 12.0), depth_sensor="oak_child", camera=cam)
    assert o_depth.method == "depth (oak_child)" and o_depth.confidence == 1.0
    assert np.linalg.norm(o_depth.point_table_mm - HEAD_POS) < 15.0
    o_iris = gaze_origin(obs, RIG, depth_frame=None, depth_sensor="oak_child", camera=cam)
    assert o_iris.method == "iris size" and np.linalg.norm(o_iris.point_table_mm - HEAD_POS) < 15.0
    holes = oak_depth(0.0)  # all invalid depth: falls through to the iris
    assert gaze_origin(obs, RIG, depth_frame=holes, depth_sensor="oak_child", camera=cam).method == "iris size"
    o_pose = gaze_origin(make_obs(T, iris=False), RIG, depth_frame=None, depth_sensor=None, camera=cam)
    assert o_pose.method == "head pose" and o_pose.confidence < o_iris.confidence
    assert np.linalg.norm(o_pose.point_table_mm - HEAD_POS) < 5.0


def test_eq3_backprojection_inverts_projection_with_distortion():
    cam = RIG.sensor(CAM).camera
    p = np.array([[120.0, -80.0, 640.0]])
    uv, _ = cam.project(p)
    np.testing.assert_allclose(eq3_backproject(cam, uv[0], 640.0), p[0], atol=1e-3)
    assert depth_at_head(np.zeros((400, 640), np.uint16), RIG.sensor("oak_child").camera,
                         np.array([0.0, 0.0, 700.0])) is None


def test_blink_holds_then_lost_face_holds_with_decay_and_says_why():
    stage = GazeStage(RIG)
    T = head_pose_table(0.0)
    first = run(stage, make_obs(T), 1_000_000_000).gaze
    blink = run(stage, make_obs(T, openness=(0.05, 0.1)), 1_100_000_000).gaze
    assert blink.source == "blink" and "blink" in blink.reason
    assert angle_between_deg(np.array(blink.direction), np.array(first.direction)) < 0.5
    lost = run(stage, None, 2_000_000_000).gaze
    assert lost.source == "held" and "no face in any camera" in lost.reason and "assumed unchanged" in lost.reason
    assert lost.confidence < blink.confidence


def test_nothing_to_hold_and_unknown_sensor_are_reported_not_raised():
    stage = GazeStage(RIG)
    g = run(stage, None, 5).gaze
    assert g.source == "none" and g.confidence == 0.0 and "no earlier gaze" in g.reason
    g2 = run(stage, make_obs(head_pose_table(), sensor="face_top"), 6).gaze
    assert g2.source == "none" and "no intrinsics" in g2.reason


def test_one_closed_eye_uses_the_other_and_calibration_samples_match_the_model():
    T = head_pose_table(0.0)
    obs = make_obs(T, openness=(0.05, 1.0))
    assert [f.eye for f in eye_feature_list(obs)] == ["right"]
    T_table_cam = RIG.sensor(CAM).T_table_sensor
    target = HEAD_POS + T.R @ head_direction_from_angles(np.array(12.0), np.array(-20.0)) * 500
    samples = calibration_samples(make_obs(T), T_table_cam, HEAD_POS, target, camera=RIG.sensor(CAM).camera)
    assert len(samples) == 2
    assert samples[0].theta_deg == pytest.approx(12.0, abs=1e-6) and samples[0].delta_deg == pytest.approx(-20.0)
    assert samples[0].h == pytest.approx(FEATURES["left"][0], abs=1e-3)
