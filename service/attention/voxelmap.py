"""The 3D point-cloud map in the table frame, fused from both depth units (issue 5 item 2).

Seed 000 Eq. (6): before a sensor's new depth frame is inserted, every map point that sensor can
see now (projects inside its image and lies in front of the measured depth there, or where the
depth is invalid only if it is nearer than the sensor's minimum range) is erased, so moved
objects leave no ghosts. Points inside the child's head/body volume are never inserted.
"""

from __future__ import annotations

import logging

import numpy as np

from gazetable.core.camera import CameraModel
from gazetable.core.geometry import Pose
from gazetable.service.attention.table import transform_points

logger = logging.getLogger(__name__)


class VoxelMap:
    """A sparse voxel map: one point (voxel centre) per occupied voxel, with a source sensor."""

    def __init__(self, *, voxel_mm: float = 6.0, bounds_mm: tuple[tuple[float, float], ...] = (
            (-900.0, 900.0), (-900.0, 900.0), (-50.0, 900.0)), erase_margin_mm: float = 15.0) -> None:
        self.voxel_mm = float(voxel_mm)
        self.lo = np.array([b[0] for b in bounds_mm], dtype=np.float64)
        self.hi = np.array([b[1] for b in bounds_mm], dtype=np.float64)
        self.dims = np.ceil((self.hi - self.lo) / self.voxel_mm).astype(np.int64)
        self.erase_margin_mm = erase_margin_mm
        self._keys = np.zeros(0, dtype=np.int64)  # sorted, unique; replaced (never changed in place)
        self._centres_of: np.ndarray | None = None
        self._centres = np.zeros((0, 3))

    def __len__(self) -> int:
        return int(self._keys.size)

    def _key(self, pts: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        idx = np.floor((pts - self.lo) / self.voxel_mm).astype(np.int64)
        ok = np.ones(idx.shape[0], dtype=bool)
        for k in range(3):  # per column: np.all(..., axis=1) over (N, 3) is several times slower
            ok &= (idx[:, k] >= 0) & (idx[:, k] < self.dims[k])
        idx = idx[ok]
        return (idx[:, 0] * self.dims[1] + idx[:, 1]) * self.dims[2] + idx[:, 2], ok

    def points(self) -> np.ndarray:
        """Voxel centres (N, 3) mm (a copy: the caller may keep or change it)."""
        return self._voxel_centres().copy()

    def _voxel_centres(self) -> np.ndarray:
        """Voxel centres of the current keys, computed once per key array (erase reuses them)."""
        if self._centres_of is not self._keys:
            self._centres, self._centres_of = self._compute_centres(), self._keys
        return self._centres

    def _compute_centres(self) -> np.ndarray:
        k = self._keys
        z = k % self.dims[2]
        y = (k // self.dims[2]) % self.dims[1]
        x = k // (self.dims[1] * self.dims[2])
        return (np.stack([x, y, z], axis=1) + 0.5) * self.voxel_mm + self.lo

    def erase_visible(self, depth_mm: np.ndarray, camera: CameraModel, T_table_cam: Pose) -> int:
        """Seed 000 Eq. (6): drop the map points this camera sees now; returns how many."""
        if self._keys.size == 0:
            return 0
        cam = camera if depth_mm.shape == (camera.height, camera.width) else camera.scaled(
            depth_mm.shape[1], depth_mm.shape[0])
        p_cam = transform_points(T_table_cam.inverse(), self._voxel_centres())
        uv, front = cam.project(p_cam)
        u = np.round(uv[:, 0]).astype(np.int64)
        v = np.round(uv[:, 1]).astype(np.int64)
        inside = front & (u >= 0) & (u < cam.width) & (v >= 0) & (v < cam.height)
        d = np.zeros(p_cam.shape[0], dtype=np.float64)
        d[inside] = depth_mm[v[inside], u[inside]]
        # seen now: in the image and in front of what the sensor measures there (free space);
        # an invalid pixel (0) says nothing, so its points stay
        seen = inside & (d > 0) & (p_cam[:, 2] < d - self.erase_margin_mm)
        n = int(seen.sum())
        self._keys = self._keys[~seen]
        return n

    def insert(self, points_table_mm: np.ndarray, *, exclude_centre_mm: np.ndarray | None = None,
               exclude_radius_mm: float = 0.0, body_half_width_mm: float = 0.0) -> int:
        """Add points (voxelised); points in the child's head sphere or body column are skipped."""
        pts = np.asarray(points_table_mm, dtype=np.float64).reshape(-1, 3)
        if not np.isfinite(pts.sum()):  # one pass in the usual all-finite case
            pts = pts[np.all(np.isfinite(pts), axis=1)]
        if exclude_centre_mm is not None and pts.size:
            c = np.asarray(exclude_centre_mm, dtype=np.float64).reshape(3)
            d2 = (pts[:, 0] - c[0]) ** 2 + (pts[:, 1] - c[1]) ** 2 + (pts[:, 2] - c[2]) ** 2
            head = d2 < exclude_radius_mm ** 2
            # the body: a column under the head on the child's side of the eyes (not the table top)
            body = ((np.abs(pts[:, 1] - c[1]) < body_half_width_mm) & (pts[:, 0] < c[0] + 50.0)
                    & (pts[:, 2] < c[2]))
            pts = pts[~(head | body)]
        keys, _ = self._key(pts)
        # np.union1d's result (sorted, unique) by merging: only the new keys are sorted, the map's
        # own sorted keys are searched, not sorted again with them
        keys = np.unique(keys)
        pos = np.searchsorted(self._keys, keys)
        known = pos < self._keys.size
        known[known] = self._keys[pos[known]] == keys[known]
        self._keys = np.insert(self._keys, pos[~known], keys[~known])
        return int((~known).sum())

    def update(self, depth_mm: np.ndarray, camera: CameraModel, T_table_cam: Pose, *, stride: int = 2,
               exclude_centre_mm: np.ndarray | None = None, exclude_radius_mm: float = 160.0,
               body_half_width_mm: float = 200.0) -> tuple[int, int]:
        """Erase what this sensor sees, then insert its new points: (erased, inserted)."""
        if depth_mm is None or depth_mm.ndim != 2 or not np.any(depth_mm):
            return 0, 0
        erased = self.erase_visible(depth_mm, camera, T_table_cam)
        cam = camera if depth_mm.shape == (camera.height, camera.width) else camera.scaled(
            depth_mm.shape[1], depth_mm.shape[0])
        pts_cam, _ = cam.backproject_depth(depth_mm, stride=stride)
        inserted = self.insert(transform_points(T_table_cam, pts_cam), exclude_centre_mm=exclude_centre_mm,
                               exclude_radius_mm=exclude_radius_mm, body_half_width_mm=body_half_width_mm)
        return erased, inserted
