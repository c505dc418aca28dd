"""Webcam intrinsics from ChArUco views: view selection, coverage guide and ``calibrateCamera``.

Views are rejected when blurred (sharpness far below the sensor's median) or duplicates of a
kept view (same corners within a few pixels); the fit refuses too few views and degenerate
sets (all nearly fronto-parallel, which leaves the focal length unobservable).
"""

from __future__ import annotations

import logging
from dataclasses import dataclass, field

import cv2
import numpy as np

from gazetable.calibration.board import BoardSpec, corner_points_mm
from gazetable.calibration.detect import BoardView
from gazetable.calibration.errors import CalibrationError
from gazetable.core.camera import CameraModel

logger = logging.getLogger(__name__)

MIN_VIEWS = 6
MIN_TILTED_VIEWS = 3
TILT_MIN_DEG = 15.0


@dataclass(slots=True)
class IntrinsicsResult:
    """A fitted lens and how it was obtained."""

    sensor_id: str
    camera: CameraModel
    rms_px: float
    used: list[str]
    rejected: list[tuple[str, str]] = field(default_factory=list)  # (view_id, reason)
    coverage: np.ndarray = field(default_factory=lambda: np.zeros((6, 8), int))


def coverage_grid(views: list[BoardView], *, image_size: tuple[int, int], cells: tuple[int, int] = (8, 6)) -> np.ndarray:
    """Corner counts per image cell, shape (rows, cols): where the guide asks for more views."""
    w, h = image_size
    grid = np.zeros((cells[1], cells[0]), dtype=int)
    if not views:
        return grid
    uv = np.concatenate([v.corners_px for v in views])
    cx = np.clip((uv[:, 0] / w * cells[0]).astype(int), 0, cells[0] - 1)
    cy = np.clip((uv[:, 1] / h * cells[1]).astype(int), 0, cells[1] - 1)
    np.add.at(grid, (cy, cx), 1)
    return grid


def coverage_advice(grid: np.ndarray) -> str:
    """Plain words for the empty regions of a coverage grid ('' when every region has corners)."""
    rows, cols = grid.shape
    names = []
    for r_name, rs in (("top", slice(0, rows // 3)), ("middle", slice(rows // 3, rows - rows // 3)),
                       ("bottom", slice(rows - rows // 3, rows))):
        for c_name, cs in (("left", slice(0, cols // 3)), ("centre", slice(cols // 3, cols - cols // 3)),
                           ("right", slice(cols - cols // 3, cols))):
            if grid[rs, cs].sum() == 0:
                names.append(f"{r_name}-{c_name}")
    return ("hold the board so it also covers the " + ", ".join(names) + " of the image") if names else ""


def select_views(views: list[BoardView], *, blur_ratio: float = 0.35,
                 duplicate_px: float = 4.0) -> tuple[list[BoardView], list[tuple[str, str]]]:
    """Drop blurred and duplicate views; returns (kept, [(view_id, reason)])."""
    if not views:
        return [], []
    sharp = np.array([v.sharpness for v in views])
    med = float(np.median(sharp)) if np.any(sharp > 0) else 0.0
    kept: list[BoardView] = []
    rejected: list[tuple[str, str]] = []
    for v, s in zip(views, sharp):
        if med > 0 and s < blur_ratio * med:
            rejected.append((v.view_id, f"blurred (sharpness {s:.0f} < {blur_ratio:.2f} x median {med:.0f})"))
            continue
        dup = next((k for k in kept if _same_view(k, v, duplicate_px)), None)
        if dup is not None:
            rejected.append((v.view_id, f"duplicate of {dup.view_id} (move or tilt the board between views)"))
            continue
        kept.append(v)
    return kept, rejected


def _same_view(a: BoardView, b: BoardView, tol_px: float) -> bool:
    common, ia, ib = np.intersect1d(a.ids, b.ids, return_indices=True)
    if common.size < 0.8 * min(a.n, b.n):
        return False
    return float(np.median(np.linalg.norm(a.corners_px[ia] - b.corners_px[ib], axis=1))) < tol_px


def view_tilts_deg(views: list[BoardView], spec: BoardSpec, camera: CameraModel) -> np.ndarray:
    """Angle between the board normal and the optical axis for each view (0 = fronto-parallel)."""
    obj = corner_points_mm(spec)
    out = np.zeros(len(views))
    for k, v in enumerate(views):
        ok, rvec, _ = cv2.solvePnP(obj[v.ids], v.corners_px, camera.K, camera.D, flags=cv2.SOLVEPNP_IPPE)
        if ok:
            R, _ = cv2.Rodrigues(rvec)
            out[k] = np.degrees(np.arccos(np.clip(abs(R[2, 2]), 0.0, 1.0)))
    return out


def calibrate_intrinsics(views: list[BoardView], *, spec: BoardSpec, sensor_id: str,
                         image_size: tuple[int, int], guess: CameraModel | None = None,
                         min_views: int = MIN_VIEWS, lens_model: str = "radial") -> IntrinsicsResult:
    """Fit the lens from the sensor's board views (k3 fixed at 0).

    ``lens_model`` "radial" (default: webcams have square pixels and negligible tangential
    distortion) fits f, cx, cy, k1, k2; "full" fits fx, fy, cx, cy, k1, k2, p1, p2.

    Raises:
        CalibrationError: no board in any view, too few usable views, or a degenerate set.
    """
    if not views:
        raise CalibrationError("no board found in any image", sensor=sensor_id,
                               todo="check the board is in view, lit and in focus, then capture again")
    kept, rejected = select_views(views)
    if len(kept) < min_views:
        raise CalibrationError(f"only {len(kept)} usable view(s) of the board ({len(rejected)} rejected), "
                               f"need {min_views}", sensor=sensor_id,
                               todo=f"capture {min_views - len(kept)} more views at different positions and tilts")
    w, h = image_size
    cam0 = guess or CameraModel.from_fov(w, h, 70.0)
    tilts = view_tilts_deg(kept, spec, cam0)
    if int(np.sum(tilts > TILT_MIN_DEG)) < MIN_TILTED_VIEWS:
        raise CalibrationError(
            f"degenerate views: only {int(np.sum(tilts > TILT_MIN_DEG))} of {len(kept)} are tilted more than "
            f"{TILT_MIN_DEG:.0f} deg (max {tilts.max():.0f} deg); the focal length cannot be measured",
            sensor=sensor_id, todo=f"capture at least {MIN_TILTED_VIEWS} views with the board tilted 20-45 deg "
                                   "left/right and up/down")
    obj = corner_points_mm(spec)
    obj_pts = [obj[v.ids].astype(np.float32) for v in kept]
    img_pts = [v.corners_px.astype(np.float32).reshape(-1, 1, 2) for v in kept]
    if lens_model not in ("radial", "full"):
        raise ValueError(f"calibrate_intrinsics: lens_model {lens_model!r} not 'radial' or 'full'")
    flags = cv2.CALIB_USE_INTRINSIC_GUESS | cv2.CALIB_FIX_K3
    if lens_model == "radial":
        flags |= cv2.CALIB_FIX_ASPECT_RATIO | cv2.CALIB_ZERO_TANGENT_DIST
    rms, K, D, _, _ = cv2.calibrateCamera(obj_pts, img_pts, (w, h), cam0.K.copy(), np.zeros(5), flags=flags,
                                          criteria=(cv2.TERM_CRITERIA_EPS | cv2.TERM_CRITERIA_COUNT, 100, 1e-10))
    D = np.asarray(D, dtype=np.float64).reshape(-1)[:5]
    cam = CameraModel(w, h, float(K[0, 0]), float(K[1, 1]), float(K[0, 2]), float(K[1, 2]),
                      tuple(float(x) for x in D))
    grid = coverage_grid(kept, image_size=image_size)
    logger.info("%s: intrinsics from %d views (%d rejected): fx %.1f fy %.1f rms %.3f px",
                sensor_id, len(kept), len(rejected), cam.fx, cam.fy, rms)
    return IntrinsicsResult(sensor_id, cam, float(rms), [v.view_id for v in kept], rejected, grid)

