"""Seed 002 Eq. (3): the 3D gaze start point from the child-facing depth unit.

    (u_s - u_0) / X_s = (v_s - v_0) / Y_s = f / Z_s

The mid-eye point (u_s, v_s) in the face camera is back-projected at Z_s, the depth of the
head in that camera's frame. The head is found in depth unit 1 by projecting the face
camera's head estimate through the rig; a robust depth (median of the valid pixels in a window
the size of the face) gives the head point, which goes back through the rig into the face
camera for Z_s. Without depth, the iris diameter (11.7 mm) or the head pose's own translation
give Z_s with lower confidence.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass

import numpy as np

from gazetable.core.camera import CameraModel
from gazetable.core.rig import Rig
from gazetable.core.types import FaceObservation, Frame

logger = logging.getLogger(__name__)

IRIS_DIAMETER_MM = 11.7
FACE_WINDOW_MM = 70.0  # half-size of the depth window around the head point (about the face)
SURFACE_TO_EYE_MM = 12.0  # the face surface the depth sees lies in front of the eyeball centres


@dataclass(frozen=True, slots=True)
class GazeOrigin:
    """The start point in the table frame, how it was found, and a confidence 0..1."""

    point_table_mm: np.ndarray
    method: str
    confidence: float


def depth_at_head(depth_mm: np.ndarray, camera: CameraModel, head_cam_mm: np.ndarray, *,
                  window_mm: float = FACE_WINDOW_MM, max_dev_mm: float = 120.0) -> np.ndarray | None:
    """The head's 3D point in the depth camera from a window around ``head_cam_mm`` (its guess).

    Valid pixels (non-zero, within ``max_dev_mm`` of the guessed depth, so the table and the
    background are left out) vote with a median; the window centre is back-projected there.
    """
    if depth_mm is None or depth_mm.ndim != 2 or head_cam_mm[2] <= 0:
        return None
    uv, ok = camera.project(head_cam_mm[None])
    if not ok[0]:
        return None
    u, v = uv[0]
    half = camera.fx * window_mm / head_cam_mm[2]
    h, w = depth_mm.shape
    x0, x1 = int(max(0, np.floor(u - half))), int(min(w, np.ceil(u + half) + 1))
    y0, y1 = int(max(0, np.floor(v - half))), int(min(h, np.ceil(v + half) + 1))
    if x1 - x0 < 2 or y1 - y0 < 2:
        return None  # the head projects outside the depth image
    win = depth_mm[y0:y1, x0:x1].astype(np.float64)
    valid = (win > 0) & (np.abs(win - head_cam_mm[2]) < max_dev_mm)
    if valid.sum() < 0.1 * win.size:
        return None
    z = float(np.median(win[valid]))
    ray = camera.pixel_rays(np.array([[u, v]]))[0]
    return ray / ray[2] * z


def eq3_backproject(camera: CameraModel, uv_px: np.ndarray, z_mm: float) -> np.ndarray:
    """Eq. (3): the camera-frame point of pixel (u_s, v_s) at depth Z_s (lens distortion undone)."""
    xy = camera.undistort_px(np.asarray(uv_px, dtype=np.float64).reshape(1, 2))[0]
    return np.array([xy[0] * z_mm, xy[1] * z_mm, z_mm])


def iris_depth_mm(obs: FaceObservation, camera: CameraModel) -> float | None:
    """Z from the iris landmarks' diameter (MediaPipe's ring points), when both eyes are seen."""
    lm = obs.landmarks_px
    if lm.shape[0] < 478:
        return None
    rings = lm[[[474, 475, 476, 477], [469, 470, 471, 472]]]
    diam = np.mean([np.linalg.norm(r[0] - r[2]) for r in rings] + [np.linalg.norm(r[1] - r[3]) for r in rings])
    if not np.isfinite(diam) or diam < 2.0:
        return None
    return float(camera.fx * IRIS_DIAMETER_MM / diam)


def gaze_origin(obs: FaceObservation, rig: Rig, *, depth_frame: Frame | None, depth_sensor: str | None,
                camera: CameraModel, surface_to_eye_mm: float = SURFACE_TO_EYE_MM) -> GazeOrigin:
    """The gaze start point in the table frame by Eq. (3), with the best depth available."""
    face_spec = rig.sensor(obs.sensor_id)
    T_table_face = face_spec.T_table_sensor
    head_face = np.asarray(obs.head_t_cam_mm, dtype=np.float64)  # mid-eye in the face camera (model origin)
    lm = obs.landmarks_px
    corners = obs.eye_corners_px
    uv = corners.reshape(-1, 2).mean(axis=0) if corners is not None else lm[168]
    z_s: float | None = None
    method, conf = "", 0.0
    if depth_frame is not None and depth_sensor is not None and depth_frame.depth_mm is not None:
        dspec = rig.sensors.get(depth_sensor)
        if dspec is not None:
            dcam = dspec.camera
            dh, dw = depth_frame.depth_mm.shape
            if (dw, dh) != (dcam.width, dcam.height):
                dcam = dcam.scaled(dw, dh)
            T_depth_face = dspec.T_table_sensor.inverse() @ T_table_face
            p_depth = depth_at_head(depth_frame.depth_mm, dcam, T_depth_face.apply(head_face))
            if p_depth is not None:
                p_face = T_depth_face.inverse().apply(p_depth)
                # The depth sees the face surface; the eyes' centres lie behind it along the view.
                view = p_face / max(np.linalg.norm(p_face), 1e-6)
                p_face = p_face + view * surface_to_eye_mm
                z_s, method, conf = float(p_face[2]), f"depth ({depth_sensor})", 1.0
    if z_s is None:
        z_iris = iris_depth_mm(obs, camera)
        if z_iris is not None and 150.0 < z_iris < 3000.0:
            z_s, method, conf = z_iris, "iris size", 0.6
    if z_s is None:
        z_s, method, conf = float(head_face[2]), "head pose", 0.4
    p_cam = eq3_backproject(camera, uv, z_s)
    return GazeOrigin(T_table_face.apply(p_cam), method, conf)
