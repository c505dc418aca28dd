"""Pinhole camera with OpenCV's radial-tangential distortion (k1, k2, p1, p2, k3)."""

from __future__ import annotations

from dataclasses import dataclass, field
from functools import lru_cache

import cv2
import numpy as np


@dataclass(frozen=True, slots=True)
class CameraModel:
    """Intrinsics of one colour (or depth-aligned) stream."""

    width: int
    height: int
    fx: float
    fy: float
    cx: float
    cy: float
    dist: tuple[float, ...] = field(default=(0.0, 0.0, 0.0, 0.0, 0.0))

    @staticmethod
    def from_fov(width: int, height: int, hfov_deg: float, *, dist: tuple[float, ...] = (0.0,) * 5) -> "CameraModel":
        """Square pixels, principal point at the centre, horizontal field of view ``hfov_deg``."""
        fx = (width / 2.0) / np.tan(np.radians(hfov_deg) / 2.0)
        return CameraModel(width, height, fx, fx, (width - 1) / 2.0, (height - 1) / 2.0, tuple(dist))

    @property
    def K(self) -> np.ndarray:
        return np.array([[self.fx, 0.0, self.cx], [0.0, self.fy, self.cy], [0.0, 0.0, 1.0]])

    @property
    def D(self) -> np.ndarray:
        return np.asarray(self.dist, dtype=np.float64)

    @property
    def hfov_deg(self) -> float:
        return float(np.degrees(2 * np.arctan(self.width / (2 * self.fx))))

    def project(self, pts_cam: np.ndarray, *, distort: bool = True) -> tuple[np.ndarray, np.ndarray]:
        """Project camera-frame points (N, 3) mm to pixels (N, 2); also returns ``z > 0`` mask."""
        p = np.asarray(pts_cam, dtype=np.float64).reshape(-1, 3)
        z = p[:, 2]
        valid = z > 1e-6
        zs = np.where(valid, z, 1.0)
        x = p[:, 0] / zs
        y = p[:, 1] / zs
        if distort and np.any(self.D):
            x, y = self._distort_normalised(x, y)
        uv = np.stack([self.fx * x + self.cx, self.fy * y + self.cy], axis=1)
        return uv, valid

    def _distort_normalised(self, x: np.ndarray, y: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        k1, k2, p1, p2, k3 = (list(self.dist) + [0.0] * 5)[:5]
        r2 = x * x + y * y
        radial = 1 + k1 * r2 + k2 * r2 * r2 + k3 * r2 ** 3
        xd = x * radial + 2 * p1 * x * y + p2 * (r2 + 2 * x * x)
        yd = y * radial + p1 * (r2 + 2 * y * y) + 2 * p2 * x * y
        return xd, yd

    def undistort_px(self, uv: np.ndarray) -> np.ndarray:
        """Distorted pixels (N, 2) to normalised image coordinates (N, 2) (x/z, y/z)."""
        pts = np.asarray(uv, dtype=np.float64).reshape(-1, 1, 2)
        if not np.any(self.D):
            out = (pts.reshape(-1, 2) - [self.cx, self.cy]) / [self.fx, self.fy]
            return out
        und = cv2.undistortPointsIter(pts, self.K, self.D, None, None,
                                      (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 40, 1e-9))
        return und.reshape(-1, 2)

    def pixel_rays(self, uv: np.ndarray) -> np.ndarray:
        """Unit ray directions in the camera frame (N, 3) through distorted pixels."""
        xy = self.undistort_px(uv)
        d = np.concatenate([xy, np.ones((xy.shape[0], 1))], axis=1)
        return d / np.linalg.norm(d, axis=1, keepdims=True)

    def backproject_depth(self, depth_mm: np.ndarray, *, stride: int = 1) -> tuple[np.ndarray, np.ndarray]:
        """Points (N, 3) in the camera frame from a depth image (0 = invalid) and their pixel idx.

        Depth is taken as z (OpenCV/depthai convention); lens distortion is undone per pixel.
        """
        d = depth_mm[::stride, ::stride]
        vs, us = np.nonzero(d)
        z = d[vs, us].astype(np.float64)
        # Undistorting every pixel (iterative) cost ~4 ms per depth frame: the normalised grid of a
        # (camera, shape, stride) never changes, so it is computed once and indexed.
        grid = _normalised_grid(self, d.shape, stride)
        xy = grid[vs, us]
        pts = np.concatenate([xy * z[:, None], z[:, None]], axis=1)
        return pts, np.stack([vs * stride, us * stride], axis=1)

    def scaled(self, width: int, height: int) -> "CameraModel":
        """The same lens at another resolution (a resized stream)."""
        sx, sy = width / self.width, height / self.height
        return CameraModel(width, height, self.fx * sx, self.fy * sy, (self.cx + 0.5) * sx - 0.5,
                           (self.cy + 0.5) * sy - 0.5, self.dist)


@lru_cache(maxsize=16)
def _normalised_grid(camera: CameraModel, shape: tuple[int, int], stride: int) -> np.ndarray:
    """(H, W, 2) normalised coordinates (x/z, y/z) of the pixels (v*stride, u*stride); read-only."""
    vs, us = np.mgrid[0:shape[0], 0:shape[1]]
    uv = np.stack([us.ravel() * stride, vs.ravel() * stride], axis=1).astype(np.float64)
    xy = camera.undistort_px(uv) if np.any(camera.D) else (uv - [camera.cx, camera.cy]) / [camera.fx, camera.fy]
    grid = np.ascontiguousarray(xy.reshape(shape[0], shape[1], 2))
    grid.flags.writeable = False
    return grid
