"""Table plane by RANSAC and objects as connected components of a height map (issue 5 item 1).

Depth unit 2 looks down on the table. Its depth is back-projected into the table frame through
the rig pose; the table plane is fitted by RANSAC (refit slowly, locked once stable); points
above it are binned into a height map on the table top; connected components with size limits
become object blobs with centroid, extent, mean UV colour (YUV as seed 001) and size.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass

import cv2
import numpy as np

from gazetable.core.camera import CameraModel
from gazetable.core.geometry import Pose

logger = logging.getLogger(__name__)


@dataclass(frozen=True, slots=True)
class Blob:
    """One object candidate from one depth frame (table frame, mm)."""

    centroid_mm: np.ndarray
    extent_mm: np.ndarray
    mean_uv: tuple[float, float]
    mean_bgr: tuple[float, float, float]
    size_mm: float
    height_mm: float
    fill: float  # area share of its bounding box: ~1 box, ~0.785 round


def fit_plane_ransac(points_mm: np.ndarray, *, iterations: int = 64, tol_mm: float = 6.0,
                     seed: int = 0) -> tuple[np.ndarray, float] | None:
    """Plane (n, d) with n.x + d = 0, n up (+z), from RANSAC + least squares on inliers, or None."""
    pts = np.asarray(points_mm, dtype=np.float64).reshape(-1, 3)
    if not np.isfinite(pts.sum()):  # one pass in the usual all-finite case
        pts = pts[np.all(np.isfinite(pts), axis=1)]
    if pts.shape[0] < 50:
        return None
    rng = np.random.default_rng(seed)
    tri = pts[rng.integers(0, pts.shape[0], size=(iterations, 3))]
    n = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    norm = np.linalg.norm(n, axis=1)
    ok = norm > 1e-6
    if not np.any(ok):
        return None
    n = n[ok] / norm[ok, None]
    d = -np.sum(n * tri[ok, 0], axis=1)
    sample = pts[rng.integers(0, pts.shape[0], size=min(4000, pts.shape[0]))]
    # all hypotheses at once; cv2.gemm: the same product as ``sample @ n.T`` without OpenBLAS's
    # threads (~2 ms CPU and ~14 ms wall on the shared 2 cores against 0.1 ms)
    counts = (np.abs(cv2.gemm(sample, n, 1.0, None, 0.0, flags=cv2.GEMM_2_T) + d) < tol_mm).sum(axis=0)
    best = int(np.argmax(counts))
    inl = pts[np.abs(pts @ n[best] + d[best]) < tol_mm]
    if inl.shape[0] < 30:
        return None
    c = np.array([inl[:, k].mean() for k in range(3)])  # per column: axis-0 mean is ~10x slower
    # the least-squares normal: the scatter matrix's smallest eigenvector (the last right-singular
    # vector of inl - c, from a 3x3 problem instead of an SVD of ~50k rows)
    x = inl - c
    _, vecs = np.linalg.eigh(x.T @ x)
    normal = vecs[:, 0] if vecs[2, 0] >= 0 else -vecs[:, 0]
    return normal, float(-normal @ c)


class TablePlane:
    """The table plane, refit slowly (exponential blend) and locked once stable."""

    def __init__(self, *, prior: tuple[float, float, float, float] = (0.0, 0.0, 1.0, 0.0),
                 blend: float = 0.2, lock_after: int = 10, stable_deg: float = 0.5, stable_mm: float = 2.0,
                 max_jump_mm: float = 60.0) -> None:
        self.normal = np.asarray(prior[:3], dtype=np.float64)
        self.normal = self.normal / np.linalg.norm(self.normal)
        self.offset_mm = float(prior[3])
        self.blend = blend
        self.lock_after = lock_after
        self.stable_deg = stable_deg
        self.stable_mm = stable_mm
        # a parallel plane this far off is not the table either (a lid, an arm over the table: on
        # the twin's demo one fit at +800 mm pulled the blended offset to +160 mm for seconds)
        self.max_jump_mm = max_jump_mm
        self.converged = False
        self.stable_count = 0
        self.locked = False
        self.fits = 0

    def update(self, points_table_mm: np.ndarray) -> None:
        if self.locked:
            return
        fit = fit_plane_ransac(points_table_mm, seed=self.fits)
        self.fits += 1
        if fit is None:
            return
        n, d = fit
        ang = float(np.degrees(np.arccos(np.clip(n @ self.normal, -1.0, 1.0))))
        # once a fit has agreed with the estimate; before that a prior far off must still move
        jump = self.converged and abs(d - self.offset_mm) > self.max_jump_mm
        if ang > 20.0 or jump:  # not the table (a wall, a big box)
            logger.debug("table plane fit rejected: %.1f deg, %.0f mm from the current plane", ang,
                         d - self.offset_mm)
            return
        new_n = (1 - self.blend) * self.normal + self.blend * n
        new_n /= np.linalg.norm(new_n)
        new_d = (1 - self.blend) * self.offset_mm + self.blend * d
        # stable: the new fit agrees with the running estimate (not merely a small step toward it)
        agrees = ang < self.stable_deg and abs(d - self.offset_mm) < self.stable_mm
        self.stable_count = self.stable_count + 1 if agrees else 0
        self.converged = self.converged or agrees
        self.normal, self.offset_mm = new_n, new_d
        if self.stable_count >= self.lock_after:
            self.locked = True
            logger.info("table plane locked: n=%s d=%.1f mm", np.round(self.normal, 4).tolist(), self.offset_mm)

    def height_mm(self, points_mm: np.ndarray) -> np.ndarray:
        return np.asarray(points_mm, dtype=np.float64) @ self.normal + self.offset_mm


def bgr_to_uv(bgr: np.ndarray) -> np.ndarray:
    """(N, 3) BGR 0-255 to (N, 2) YUV chroma (U, V) in -0.5..0.5 (BT.601)."""
    c = np.asarray(bgr, dtype=np.float64).reshape(-1, 3) / 255.0
    b, g, r = c[:, 0], c[:, 1], c[:, 2]
    y = 0.299 * r + 0.587 * g + 0.114 * b
    return np.stack([0.492 * (b - y), 0.877 * (r - y)], axis=1)


def table_points(depth_mm: np.ndarray, camera: CameraModel, T_table_cam: Pose, *,
                 stride: int = 2) -> tuple[np.ndarray, np.ndarray]:
    """Depth image -> table-frame points (N, 3) and their pixel (row, col) indices."""
    if depth_mm.ndim != 2 or depth_mm.shape != (camera.height, camera.width):
        if depth_mm.ndim == 2:
            camera = camera.scaled(depth_mm.shape[1], depth_mm.shape[0])
        else:
            raise ValueError(f"depth image of shape {depth_mm.shape} is not 2-D")
    pts_cam, rc = camera.backproject_depth(depth_mm, stride=stride)
    return transform_points(T_table_cam, pts_cam), rc


def transform_points(T: Pose, pts: np.ndarray) -> np.ndarray:
    """``T.apply`` for (N, 3) points through cv2.transform: the same float64 result (max
    difference 0 on a 61k-point depth frame) at ~1/10 of the time of numpy's (N, 3) @ (3, 3)."""
    p = np.ascontiguousarray(pts, dtype=np.float64).reshape(-1, 1, 3)
    return cv2.transform(p, np.c_[T.R, T.t]).reshape(-1, 3)


def segment_objects(points_mm: np.ndarray, colours_bgr: np.ndarray, plane: TablePlane, *,
                    table_size_mm: tuple[float, float], cell_mm: float = 8.0, min_height_mm: float = 12.0,
                    max_height_mm: float = 400.0, min_area_mm2: float = 600.0,
                    max_area_frac: float = 0.25) -> list[Blob]:
    """Objects on the table top: height map of points above the plane, connected components.

    A component larger than ``max_area_frac`` of the table (an arm, a lid over everything) or
    smaller than ``min_area_mm2`` is dropped.
    """
    pts = np.asarray(points_mm, dtype=np.float64).reshape(-1, 3)
    cols = np.asarray(colours_bgr, dtype=np.float64).reshape(-1, 3)
    if pts.shape[0] == 0:
        return []
    h = plane.height_mm(pts)
    lx, ly = table_size_mm[0] / 2.0, table_size_mm[1] / 2.0
    keep = (np.isfinite(h) & (h > min_height_mm) & (h < max_height_mm)
            & (np.abs(pts[:, 0]) < lx) & (np.abs(pts[:, 1]) < ly))
    if not np.any(keep):
        return []
    pts, cols, h = pts[keep], cols[keep], h[keep]
    nx, ny = int(np.ceil(2 * lx / cell_mm)), int(np.ceil(2 * ly / cell_mm))
    ix = np.clip(((pts[:, 0] + lx) / cell_mm).astype(np.int64), 0, nx - 1)
    iy = np.clip(((pts[:, 1] + ly) / cell_mm).astype(np.int64), 0, ny - 1)
    hmap = np.zeros((nx, ny), dtype=np.float32)
    np.maximum.at(hmap, (ix, iy), h.astype(np.float32))
    occ = (hmap > 0).astype(np.uint8)
    occ = cv2.morphologyEx(occ, cv2.MORPH_CLOSE, np.ones((3, 3), np.uint8))  # bridge depth holes
    n_lab, labels, stats, _ = cv2.connectedComponentsWithStats(occ, connectivity=8)
    lab = labels[ix, iy]
    cell_area = cell_mm * cell_mm
    table_area = 4 * lx * ly
    n_lab_pts = np.bincount(lab, minlength=n_lab)
    blobs: list[Blob] = []
    order = np.argsort(lab, kind="stable")  # group points by label without a per-point loop
    bounds = np.concatenate([[0], np.cumsum(n_lab_pts)])
    for k in range(1, n_lab):  # per component (a handful), not per point
        area = float(stats[k, cv2.CC_STAT_AREA]) * cell_area
        if area < min_area_mm2 or area > max_area_frac * table_area or n_lab_pts[k] < 8:
            continue
        sel = order[bounds[k]:bounds[k + 1]]
        p, c = pts[sel], cols[sel]
        lo, hi = p.min(axis=0), p.max(axis=0)
        top = float(np.percentile(h[sel], 95))
        ext = np.array([hi[0] - lo[0], hi[1] - lo[1], top])
        centroid = np.array([(lo[0] + hi[0]) / 2, (lo[1] + hi[1]) / 2, top / 2])
        bbox_cells = max(1.0, float(stats[k, cv2.CC_STAT_WIDTH] * stats[k, cv2.CC_STAT_HEIGHT]))
        fill = float(stats[k, cv2.CC_STAT_AREA]) / bbox_cells
        uv = bgr_to_uv(c).mean(axis=0)
        blobs.append(Blob(centroid, ext, (float(uv[0]), float(uv[1])), tuple(float(x) for x in c.mean(axis=0)),
                          float(np.linalg.norm(ext)), top, fill))
    return blobs
