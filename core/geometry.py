"""Rigid transforms, rays and angles (vectorised; points are (..., 3) arrays in mm).

Conventions: a ``Pose`` named ``T_a_b`` maps coordinates in frame b into frame a. The table
frame has its origin at the table-top centre, x toward the robot, z up. Camera frames use
OpenCV axes (x right, y down, z forward).
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np


@dataclass(frozen=True, slots=True)
class Pose:
    """A rigid transform x_a = R @ x_b + t."""

    R: np.ndarray
    t: np.ndarray

    @staticmethod
    def identity() -> "Pose":
        return Pose(np.eye(3), np.zeros(3))

    @staticmethod
    def from_rvec(rvec: np.ndarray, tvec: np.ndarray) -> "Pose":
        R, _ = cv2.Rodrigues(np.asarray(rvec, dtype=np.float64).reshape(3, 1))
        return Pose(R, np.asarray(tvec, dtype=np.float64).reshape(3))

    @staticmethod
    def from_matrix(m: np.ndarray) -> "Pose":
        m = np.asarray(m, dtype=np.float64)
        return Pose(m[:3, :3].copy(), m[:3, 3].copy())

    def matrix(self) -> np.ndarray:
        m = np.eye(4)
        m[:3, :3] = self.R
        m[:3, 3] = self.t
        return m

    def rvec(self) -> np.ndarray:
        r, _ = cv2.Rodrigues(np.asarray(self.R, dtype=np.float64))
        return r.reshape(3)

    def inverse(self) -> "Pose":
        Rt = self.R.T
        return Pose(Rt, -Rt @ self.t)

    def __matmul__(self, other: "Pose") -> "Pose":
        return Pose(self.R @ other.R, self.R @ other.t + self.t)

    def apply(self, pts: np.ndarray) -> np.ndarray:
        """Transform points (..., 3)."""
        p = np.asarray(pts, dtype=np.float64)
        return p @ self.R.T + self.t

    def rotate(self, vecs: np.ndarray) -> np.ndarray:
        """Rotate direction vectors (..., 3) (no translation)."""
        return np.asarray(vecs, dtype=np.float64) @ self.R.T


def normalize(v: np.ndarray, *, axis: int = -1) -> np.ndarray:
    """Unit vectors along ``axis``; zero vectors stay zero instead of becoming NaN."""
    v = np.asarray(v, dtype=np.float64)
    n = np.linalg.norm(v, axis=axis, keepdims=True)
    return np.divide(v, n, out=np.zeros_like(v), where=n > 0)


def look_at(eye_mm: np.ndarray, target_mm: np.ndarray, *, up: np.ndarray = np.array([0.0, 0.0, 1.0])) -> Pose:
    """``T_world_cam`` for an OpenCV camera at ``eye`` looking at ``target`` (image up ~ ``up``)."""
    eye = np.asarray(eye_mm, dtype=np.float64)
    z = normalize(np.asarray(target_mm, dtype=np.float64) - eye)
    x = np.cross(z, up)
    if np.linalg.norm(x) < 1e-9:  # looking straight along ``up``: pick any x
        x = np.cross(z, np.array([1.0, 0.0, 0.0]))
    x = normalize(x)
    y = np.cross(z, x)
    return Pose(np.stack([x, y, z], axis=1), eye)


def angle_between_deg(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Angle between direction vectors (..., 3), degrees, numerically safe near 0 and 180."""
    a = normalize(a)
    b = normalize(b)
    cross = np.linalg.norm(np.cross(a, b), axis=-1)
    dot = np.sum(a * b, axis=-1)
    return np.degrees(np.arctan2(cross, dot))


def yaw_pitch_deg(d: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Yaw (about z, from +x toward +y) and pitch (up from the x-y plane) of directions."""
    d = normalize(d)
    yaw = np.degrees(np.arctan2(d[..., 1], d[..., 0]))
    pitch = np.degrees(np.arcsin(np.clip(d[..., 2], -1.0, 1.0)))
    return yaw, pitch


def direction_from_yaw_pitch(yaw_deg: np.ndarray, pitch_deg: np.ndarray) -> np.ndarray:
    """Inverse of :func:`yaw_pitch_deg`."""
    y = np.radians(yaw_deg)
    p = np.radians(pitch_deg)
    return np.stack([np.cos(p) * np.cos(y), np.cos(p) * np.sin(y), np.sin(p)], axis=-1)


def rotation_about(axis: np.ndarray, angle_deg: float) -> np.ndarray:
    """Rotation matrix about a unit axis."""
    r = normalize(np.asarray(axis, dtype=np.float64)) * np.radians(angle_deg)
    R, _ = cv2.Rodrigues(r.reshape(3, 1))
    return R


def rotation_angle_deg(Ra: np.ndarray, Rb: np.ndarray) -> float:
    """The angle of the relative rotation Ra^T Rb, degrees."""
    c = (np.trace(Ra.T @ Rb) - 1.0) / 2.0
    return float(np.degrees(np.arccos(np.clip(c, -1.0, 1.0))))


def ray_point_distance(origin: np.ndarray, direction: np.ndarray, pts: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Distance along (a) and across (l) a ray for points (N, 3): seed 000's a(q), l(q)."""
    d = normalize(direction)
    v = np.asarray(pts, dtype=np.float64) - np.asarray(origin, dtype=np.float64)
    a = v @ d
    l = np.linalg.norm(v - a[..., None] * d, axis=-1)
    return a, l
