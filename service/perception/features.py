"""Per-eye Eq. (2) features and head-frame geometry of one face observation.

Shared by the gaze stage and by whoever collects calibration samples (the wizard, the
benchmarks): the same features go into the fit and into the run-time model.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass

import numpy as np

from gazetable.calibration.gaze_model import EyeSide, GazeSample, angles_from_head_direction, eye_features
from gazetable.core.camera import CameraModel
from gazetable.core.geometry import Pose
from gazetable.core.types import FaceObservation
from gazetable.service.perception.face_model import CHILD_IPD_MM, EYE_CORNERS

logger = logging.getLogger(__name__)

SIDES: tuple[EyeSide, EyeSide] = ("left", "right")


@dataclass(frozen=True, slots=True)
class EyeFeature:
    """Eq. (2) inputs of one eye and how much to trust them (0..1)."""

    eye: EyeSide
    h: float
    v: float
    width_px: float
    confidence: float
    # 3D eye-model inputs (calibration/eye_model.py): the corner midpoint and the pupil's camera
    # ray in head-oriented camera coordinates; None without a camera.
    anchor_head_mm: tuple[float, float, float] | None = None
    ray_head: tuple[float, float, float] | None = None


PUPIL_PLANE_MM = 4.0  # the iris plane lies ~4 mm in front of the canthi (head-frame x)

# MediaPipe landmarks that move with neither the lids nor the iris: the nose bridge and, per eye
# (0 = the child's left), the cheek below and the brow above. The corner landmarks slide with
# the lids (on the twin by ~85 % of the pupil's vertical movement), which flattens the vertical
# feature and the 3D anchor; these neighbours place the eye vertically instead.
RIGID_BRIDGE = (168, 6, 197, 195, 9, 8)
RIGID_CHEEK = ((346, 347, 348, 349, 350, 357, 453), (117, 118, 119, 120, 121, 128, 233))
RIGID_BROW = ((300, 293, 334, 296, 336, 285, 295, 282, 283, 276), (70, 63, 105, 66, 107, 55, 65, 52, 53, 46))
MAX_RIGID_SPREAD = 0.2  # median disagreement among the neighbours (of L) above which they are not used


def rigid_corners_px(obs: FaceObservation, camera: CameraModel, mesh_mm: np.ndarray, *, eye_index: int) -> np.ndarray:
    """The eye's corner landmarks (2, 2) moved across the corner line to where the rigid neighbours
    put them: the mesh's corner midpoint placed by the head pose, shifted by the neighbours' median
    landmark-minus-mesh residual (which cancels the pose's translation error near the eye).
    Along the line the landmarks stay (they are the steadier there). Unchanged when the neighbours
    disagree (a partial face, synthetic landmarks) or do not project.
    """
    e = eye_index
    c = np.asarray(obs.landmarks_px[EYE_CORNERS[e]], dtype=np.float64)
    L = float(np.linalg.norm(c[1] - c[0]))
    if not (np.isfinite(L) and L > 1e-6):
        return c
    idx = np.array(RIGID_BRIDGE + RIGID_CHEEK[e] + RIGID_BROW[e])
    R = np.asarray(obs.head_R_cam, dtype=np.float64)
    t = np.asarray(obs.head_t_cam_mm, dtype=np.float64)
    uv, ok = camera.project(mesh_mm[np.r_[EYE_CORNERS[e], idx]] @ R.T + t)
    if not np.all(ok) or not np.all(np.isfinite(uv)):
        return c
    res = np.asarray(obs.landmarks_px[idx], dtype=np.float64) - uv[2:]
    med = np.median(res, axis=0)
    if not np.all(np.isfinite(med)) or float(np.median(np.linalg.norm(res - med, axis=1))) > MAX_RIGID_SPREAD * L:
        return c
    u = (c[1] - c[0]) / L
    up = np.array([-u[1], u[0]])
    return c + float((uv[:2].mean(axis=0) + med - c.mean(axis=0)) @ up) * up


def frontalise(obs: FaceObservation, camera: CameraModel, pts_px: np.ndarray, *, plane_x_mm: float) -> np.ndarray:
    """Pixels (N, 2) back-projected onto the head-frame plane x = ``plane_x_mm``: head (N, 3) mm.

    This undoes the view: the same eye rotation gives the same point whichever camera sees it,
    so Eq. (2)'s D_cp, L and alpha measured here do not grow with the head's yaw to the camera.
    """
    R = np.asarray(obs.head_R_cam, dtype=np.float64)
    t = np.asarray(obs.head_t_cam_mm, dtype=np.float64)
    rays = camera.pixel_rays(np.asarray(pts_px, dtype=np.float64).reshape(-1, 2)) @ R  # into the head frame
    o = -R.T @ t  # the camera centre in the head frame
    with np.errstate(divide="ignore", invalid="ignore"):
        s = (plane_x_mm - o[0]) / rays[:, 0]
    return o + s[:, None] * rays


def eye_geometry_head(obs: FaceObservation, camera: CameraModel, corners_px: np.ndarray, pupil_px: np.ndarray,
                      *, eye_index: int) -> tuple[np.ndarray, np.ndarray]:
    """(anchor, ray) of one eye for the 3D eye model, rotated into the head's orientation.

    The anchor is the corner midpoint's pixel back-projected at the depth the head pose gives the
    model's corner midpoint: its image position comes from the landmarks around that eye, which
    on the twin placed the eyeball better than the whole-face pose (whose translation is off by
    centimetres in depth for a child's face against the adult mesh).
    """
    R = np.asarray(obs.head_R_cam, dtype=np.float64)
    t = np.asarray(obs.head_t_cam_mm, dtype=np.float64)
    mid_model = np.array([0.0, (0.5 if eye_index == 0 else -0.5) * CHILD_IPD_MM, 0.0])
    z = float((R @ mid_model + t)[2])
    rays = camera.pixel_rays(np.stack([np.asarray(corners_px, np.float64).mean(axis=0),
                                       np.asarray(pupil_px, np.float64).reshape(2)]))
    anchor = rays[0] / rays[0][2] * z
    ray = rays[1] / np.linalg.norm(rays[1])
    return R.T @ anchor, R.T @ ray


def eye_feature_list(obs: FaceObservation, *, use: str = "eye_centres", full_width_px: float = 24.0,
                     closed_below: float = 0.2, camera: CameraModel | None = None,
                     mesh_mm: np.ndarray | None = None) -> list[EyeFeature]:
    """The usable eyes of ``obs``: pupil from ``eye_centres`` (Eq. 1 / mix) or ``iris`` landmarks.

    With ``camera`` the horizontal feature is measured frontalised into the head frame (see
    :func:`frontalise`); without it Eq. (2) runs on the image pixels as in the paper. With
    ``mesh_mm`` too (the head model, 468 x 3) the vertical feature and the 3D anchor use the
    corners placed by the rigid neighbours (:func:`rigid_corners_px`).
    Confidence grows with openness and apparent eye width (a foreshortened far eye counts less);
    eyes that are missing, closed or not finite are left out.
    """
    if obs.eye_corners_px is None:
        return []
    pupils = obs.eye_centres_px if use == "eye_centres" and obs.eye_centres_px is not None else obs.iris_centres_px
    if pupils is None:
        return []
    out = []
    for e, side in enumerate(SIDES):
        if obs.view.eye_missing[e]:
            continue
        openness = float(obs.eye_openness[e])
        if openness < closed_below:
            continue
        p = pupils[e]
        if not np.all(np.isfinite(p)) and obs.iris_centres_px is not None:
            p = obs.iris_centres_px[e]  # Eq. (1) found nothing: the landmark is still a pupil
        corners = obs.eye_corners_px[e]
        width = float(np.linalg.norm(corners[1] - corners[0]))
        if camera is not None:
            c3 = frontalise(obs, camera, corners, plane_x_mm=0.0)
            p3 = frontalise(obs, camera, p[None], plane_x_mm=PUPIL_PLANE_MM)[0]
            # Eq. (2) in the face plane seen from the front: (y, z) of the head frame, with the
            # image-like axes (x right = the child's left as a camera in front sees it, y down).
            to2d = lambda q: np.array([q[..., 1], -q[..., 2]]).T  # noqa: E731
            h, _, _ = eye_features(to2d(c3[0]), to2d(c3[1]), to2d(p3), eye=side)
            # Vertical stays in the image as in the paper, against the corner landmarks: on the twin
            # its correlation with the true eye pitch was 0.80 so, 0.68 against the model's corners
            # and ~0 frontalised (a millimetre of head-pose translation is ~0.05 L of v).
            full = obs.landmarks_px.shape[0] >= 468
            lm_corners = obs.landmarks_px[EYE_CORNERS[e]] if full else corners
            if full and mesh_mm is not None:
                lm_corners = rigid_corners_px(obs, camera, mesh_mm, eye_index=e)
            _, v, _ = eye_features(lm_corners[0], lm_corners[1], p, eye=side)
            anchor, ray = eye_geometry_head(obs, camera, lm_corners, p, eye_index=e)
        else:
            h, v, _ = eye_features(corners[0], corners[1], p, eye=side)
        if not (np.isfinite(h) and np.isfinite(v)) or width < 4.0:
            continue
        conf = float(np.clip(openness / 0.6, 0.0, 1.0) * np.clip(width / full_width_px, 0.0, 1.0))
        geo = {}
        if camera is not None and np.all(np.isfinite(anchor)) and np.all(np.isfinite(ray)):
            geo = {"anchor_head_mm": tuple(float(c) for c in anchor), "ray_head": tuple(float(c) for c in ray)}
        out.append(EyeFeature(side, float(h), float(v), float(width), conf, **geo))
    return out


def head_pose_table(obs: FaceObservation, T_table_cam: Pose) -> Pose:
    """``T_table_head``: the head frame (x forward, y left, z up, origin mid-eye) in the table."""
    return T_table_cam @ Pose(np.asarray(obs.head_R_cam, dtype=np.float64),
                              np.asarray(obs.head_t_cam_mm, dtype=np.float64))


def target_angles_head_deg(obs: FaceObservation, T_table_cam: Pose, origin_table_mm: np.ndarray,
                           target_table_mm: np.ndarray) -> tuple[float, float]:
    """(theta, delta) of the direction origin -> target in the observed head frame, degrees."""
    R = head_pose_table(obs, T_table_cam).R
    d = np.asarray(target_table_mm, dtype=np.float64) - np.asarray(origin_table_mm, dtype=np.float64)
    th, de = angles_from_head_direction(R.T @ d)
    return float(th), float(de)


def calibration_samples(obs: FaceObservation, T_table_cam: Pose, origin_table_mm: np.ndarray,
                        target_table_mm: np.ndarray, *, use: str = "eye_centres",
                        camera: CameraModel | None = None, mesh_mm: np.ndarray | None = None) -> list[GazeSample]:
    """Gaze-model samples (one per usable eye) for a frame where the child looks at a known target.

    Pass the same ``camera`` and ``mesh_mm`` the gaze stage uses (it frontalises with the rig's
    intrinsics) so the fitted parameters match the features at run time.
    """
    th, de = target_angles_head_deg(obs, T_table_cam, origin_table_mm, target_table_mm)
    return [GazeSample(f.h, f.v, th, de, f.eye, weight=max(f.confidence, 1e-3), anchor_head_mm=f.anchor_head_mm,
                       ray_head=f.ray_head)
            for f in eye_feature_list(obs, use=use, camera=camera, mesh_mm=mesh_mm)]
