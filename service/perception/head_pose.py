"""Head pose in a camera's frame: solvePnP against the metric face model, or MediaPipe's matrix.

Both return ``(R, t_mm)`` mapping head-frame points (x forward, y child's left, z up, origin at
mid-eye, mm) into the camera's OpenCV frame. ``pnp`` uses the camera's real intrinsics and
distortion; ``mediapipe`` takes the rotation of MediaPipe's facial transformation (which
assumes its own virtual camera) and solves only the translation against our intrinsics.
"""

from __future__ import annotations

import logging
from typing import Literal

import cv2
import numpy as np

from gazetable.core.camera import CameraModel
from gazetable.service.perception.face_model import CANONICAL_TO_HEAD, RIGID_POINTS

logger = logging.getLogger(__name__)

HeadPoseMethod = Literal["pnp", "mediapipe"]
_GL_TO_CV = np.diag([1.0, -1.0, -1.0])


def forward_in_camera(R: np.ndarray) -> np.ndarray:
    """The head's forward axis (head +x) in camera coordinates."""
    return np.asarray(R, dtype=np.float64)[:, 0]


def frontalness_deg(R: np.ndarray, t_mm: np.ndarray) -> float:
    """Angle between the head's forward axis and the direction from the head to the camera."""
    f = forward_in_camera(R)
    to_cam = -np.asarray(t_mm, dtype=np.float64)
    n = np.linalg.norm(to_cam)
    if n < 1e-6:
        return 180.0
    c = float(np.clip(f @ (to_cam / n), -1.0, 1.0))
    return float(np.degrees(np.arccos(c)))


def _solve_translation(R: np.ndarray, model_mm: np.ndarray, xy: np.ndarray) -> np.ndarray:
    """Least-squares t with R fixed from normalised image points: (R P + t) parallel to (x, y, 1)."""
    Q = model_mm @ R.T
    n = xy.shape[0]
    A = np.zeros((2 * n, 3))
    b = np.zeros(2 * n)
    A[0::2, 0] = 1.0
    A[0::2, 2] = -xy[:, 0]
    b[0::2] = xy[:, 0] * Q[:, 2] - Q[:, 0]
    A[1::2, 1] = 1.0
    A[1::2, 2] = -xy[:, 1]
    b[1::2] = xy[:, 1] * Q[:, 2] - Q[:, 1]
    t, *_ = np.linalg.lstsq(A, b, rcond=None)
    return t


def head_pose_pnp(landmarks_px: np.ndarray, model_mm: np.ndarray, camera: CameraModel, *,
                  guess: tuple[np.ndarray, np.ndarray] | None = None) -> tuple[np.ndarray, np.ndarray, float] | None:
    """solvePnP on the rigid landmarks; returns (R, t_mm, rms reprojection px) or None."""
    idx = RIGID_POINTS
    img = np.ascontiguousarray(landmarks_px[idx], dtype=np.float64).reshape(-1, 1, 2)
    obj = np.ascontiguousarray(model_mm[idx], dtype=np.float64).reshape(-1, 1, 3)
    try:
        if guess is not None:
            rvec0, _ = cv2.Rodrigues(guess[0])
            ok, rvec, tvec = cv2.solvePnP(obj, img, camera.K, camera.D, rvec0.copy(),
                                          guess[1].reshape(3, 1).copy(), True, cv2.SOLVEPNP_ITERATIVE)
        else:
            ok, rvec, tvec = cv2.solvePnP(obj, img, camera.K, camera.D, flags=cv2.SOLVEPNP_SQPNP)
            if ok:
                ok, rvec, tvec = cv2.solvePnP(obj, img, camera.K, camera.D, rvec, tvec, True,
                                              cv2.SOLVEPNP_ITERATIVE)
    except cv2.error as exc:
        logger.debug("solvePnP failed: %s", exc)
        return None
    if not ok or not np.all(np.isfinite(rvec)) or not np.all(np.isfinite(tvec)) or float(tvec.reshape(-1)[2]) <= 0:
        return None
    R, _ = cv2.Rodrigues(rvec)
    proj, _ = cv2.projectPoints(obj, rvec, tvec, camera.K, camera.D)
    rms = float(np.sqrt(np.mean(np.sum((proj.reshape(-1, 2) - img.reshape(-1, 2)) ** 2, axis=1))))
    return R, tvec.reshape(3), rms


def head_pose_mediapipe(transform: np.ndarray, landmarks_px: np.ndarray, model_mm: np.ndarray,
                        camera: CameraModel) -> tuple[np.ndarray, np.ndarray, float] | None:
    """Rotation from MediaPipe's 4x4 (canonical -> OpenGL camera), translation against our camera."""
    M = np.asarray(transform, dtype=np.float64)
    if M.shape != (4, 4) or not np.all(np.isfinite(M)):
        return None
    U, _, Vt = np.linalg.svd(M[:3, :3])  # drop MediaPipe's scale, keep the rotation
    R_gl = U @ Vt
    R = _GL_TO_CV @ R_gl @ CANONICAL_TO_HEAD.T
    xy = camera.undistort_px(landmarks_px[RIGID_POINTS])
    t = _solve_translation(R, model_mm[RIGID_POINTS], xy)
    if not np.all(np.isfinite(t)) or t[2] <= 0:
        return None
    uv, _ = camera.project(model_mm[RIGID_POINTS] @ R.T + t)
    rms = float(np.sqrt(np.mean(np.sum((uv - landmarks_px[RIGID_POINTS]) ** 2, axis=1))))
    return R, t, rms


def estimate_head_pose(method: HeadPoseMethod, landmarks_px: np.ndarray, model_mm: np.ndarray,
                       camera: CameraModel, *, transform: np.ndarray | None = None,
                       guess: tuple[np.ndarray, np.ndarray] | None = None) -> tuple[np.ndarray, np.ndarray, float] | None:
    """Dispatch to the chosen method; falls back to PnP when MediaPipe gave no matrix."""
    if method == "mediapipe" and transform is not None:
        out = head_pose_mediapipe(transform, landmarks_px, model_mm, camera)
        if out is not None:
            return out
    return head_pose_pnp(landmarks_px, model_mm, camera, guess=guess)
