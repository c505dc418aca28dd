"""Render a planar board (a ChArUco print) through any rig camera, with its lens distortion.

Exact: every output pixel's ray (lens distortion undone with core/camera.py) is intersected
with the board plane and the texture is sampled there with ``cv2.remap``; a texture pyramid level
is chosen from the pixel footprint so small, far boards do not alias. Blur and noise follow. The
ground-truth pixel of every board corner comes back with the image, so the id of each detected
corner is known to benchmarks and tests.
"""

from __future__ import annotations

import functools
import logging
from dataclasses import dataclass

import cv2
import numpy as np

from gazetable.core.camera import CameraModel
from gazetable.core.geometry import Pose

logger = logging.getLogger(__name__)

PAPER_GREY = 235  # the back of the print and its margin are paper, not black


@dataclass(frozen=True, slots=True)
class BoardTexture:
    """A texture covering the board-frame rectangle from ``origin_mm`` with ``mm_per_px`` texels."""

    levels: tuple[np.ndarray, ...]  # the texture and its pyrDown pyramid, float32
    origin_mm: tuple[float, float]
    mm_per_px: float

    @staticmethod
    def from_image(image: np.ndarray, *, origin_mm: tuple[float, float], mm_per_px: float) -> "BoardTexture":
        if image.ndim != 2 or image.dtype != np.uint8:
            raise ValueError(f"board texture: expected a 2-D uint8 grey image, got {image.shape} {image.dtype}")
        levels = [image.astype(np.float32)]
        while min(levels[-1].shape) > 32 and len(levels) < 8:
            levels.append(cv2.pyrDown(levels[-1]))
        return BoardTexture(tuple(levels), origin_mm, mm_per_px)

    @staticmethod
    def charuco(*, squares_x: int, squares_y: int, square_mm: float, marker_mm: float, dictionary: str,
                px_per_mm: float = 8.0, margin_mm: float = 10.0) -> "BoardTexture":
        """A ChArUco print (board frame origin at the first square's corner) with a paper margin."""
        d = cv2.aruco.getPredefinedDictionary(getattr(cv2.aruco, dictionary))
        board = cv2.aruco.CharucoBoard((squares_x, squares_y), square_mm, marker_mm, d)
        w, h = int(round(squares_x * square_mm * px_per_mm)), int(round(squares_y * square_mm * px_per_mm))
        img = board.generateImage((w, h), marginSize=0, borderBits=1)
        m = int(round(margin_mm * px_per_mm))
        img = cv2.copyMakeBorder(img, m, m, m, m, cv2.BORDER_CONSTANT, value=PAPER_GREY)
        return BoardTexture.from_image(img, origin_mm=(-m / px_per_mm, -m / px_per_mm), mm_per_px=1.0 / px_per_mm)


@functools.lru_cache(maxsize=16)
def _normalised_rays(camera: CameraModel) -> np.ndarray:
    """Undistorted normalised (x, y) of every pixel centre, (H, W, 2) float32; cached per lens."""
    vs, us = np.mgrid[0:camera.height, 0:camera.width]
    uv = np.stack([us.ravel(), vs.ravel()], axis=1).astype(np.float64)
    xy = camera.undistort_px(uv)
    return xy.reshape(camera.height, camera.width, 2).astype(np.float32)


def _background(camera: CameraModel, seed: int) -> np.ndarray:
    """A textured mid-grey background (a table, a room) so the detector sees clutter, not void."""
    rng = np.random.default_rng(seed)
    small = rng.uniform(60, 160, size=(max(camera.height // 40, 2), max(camera.width // 40, 2))).astype(np.float32)
    return cv2.resize(small, (camera.width, camera.height), interpolation=cv2.INTER_CUBIC)


def render_board(texture: BoardTexture, camera: CameraModel, T_cam_board: Pose, *,
                 corners_mm: np.ndarray | None = None, blur_sigma_px: float = 0.0, noise_sigma: float = 0.0,
                 gain: float = 1.0, rng: np.random.Generator | None = None,
                 background_seed: int = 0) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Render the board at ``T_cam_board`` (board -> camera) into a BGR image.

    Args:
        corners_mm: board-frame points (N, 3) whose true pixels are returned (e.g. ChArUco corners).
        blur_sigma_px: Gaussian blur (defocus/motion stand-in), pixels.
        noise_sigma: additive Gaussian pixel noise, grey levels.
        gain: illumination factor applied to the board.

    Returns:
        (image HxWx3 uint8, true distorted pixels (N, 2), visible mask (N,)): a corner is visible
        when it is in front of the camera, inside the image and on the printed side of the board.
    """
    if rng is None:
        rng = np.random.default_rng(0)
    R = np.asarray(T_cam_board.R, dtype=np.float64)
    t = np.asarray(T_cam_board.t, dtype=np.float64)
    xy = _normalised_rays(camera)
    n = R[:, 2]
    nf = n.astype(np.float32)
    denom = nf[0] * xy[..., 0] + nf[1] * xy[..., 1] + nf[2]
    with np.errstate(divide="ignore", invalid="ignore"):
        s = np.float32(n @ t) / denom  # ray parameter (z of the hit point)
    hit = np.isfinite(s) & (s > 1e-3)
    s = np.where(hit, s, np.float32(0.0))  # rays missing the plane: no inf/nan downstream
    px = xy[..., 0] * s - np.float32(t[0])
    py = xy[..., 1] * s - np.float32(t[1])
    pz = s - np.float32(t[2])
    Rt = R.T.astype(np.float32)
    bx = Rt[0, 0] * px + Rt[0, 1] * py + Rt[0, 2] * pz
    by = Rt[1, 0] * px + Rt[1, 1] * py + Rt[1, 2] * pz
    mu = (bx - np.float32(texture.origin_mm[0])) / np.float32(texture.mm_per_px) - 0.5
    mv = (by - np.float32(texture.origin_mm[1])) / np.float32(texture.mm_per_px) - 0.5
    mu[~hit] = -1e6
    mv[~hit] = -1e6
    # Texels per output pixel near the board centre picks the pyramid level (mip-mapping).
    c_uv, c_ok = camera.project(t.reshape(1, 3), distort=True)
    cu = int(np.clip(c_uv[0, 0], 1, camera.width - 2))
    cv_ = int(np.clip(c_uv[0, 1], 1, camera.height - 2))
    footprint = float(np.hypot(mu[cv_, cu + 1] - mu[cv_, cu], mv[cv_, cu + 1] - mv[cv_, cu]))
    levels = texture.levels
    level = int(np.clip(np.floor(np.log2(max(footprint, 1.0))), 0, len(levels) - 1)) if np.isfinite(footprint) else 0
    scale = np.float32(2.0 ** level)
    src = levels[level]
    # pyrDown centres dst pixel i on src pixel 2i, so a level's coordinate is the base one / 2^L.
    mu_l = mu / scale
    mv_l = mv / scale
    front = float(n @ t) > 0  # board z points away from the camera: the printed side faces it
    if not front:
        src = np.full_like(src, PAPER_GREY)
    board = cv2.remap(src, mu_l, mv_l, cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT,
                      borderValue=-1.0)
    inside = board >= 0
    img = np.where(inside, board * np.float32(gain), _background(camera, background_seed))
    if blur_sigma_px > 0:
        img = cv2.GaussianBlur(img, (0, 0), blur_sigma_px)
    if noise_sigma > 0:
        img = img + rng.normal(0.0, noise_sigma, size=img.shape).astype(np.float32)
    grey = np.clip(img, 0, 255).astype(np.uint8)
    bgr = cv2.cvtColor(grey, cv2.COLOR_GRAY2BGR)
    if corners_mm is None:
        return bgr, np.zeros((0, 2)), np.zeros(0, dtype=bool)
    pts_cam = T_cam_board.apply(np.asarray(corners_mm, dtype=np.float64).reshape(-1, 3))
    uv, ok = camera.project(pts_cam)
    ok &= (uv[:, 0] >= 0) & (uv[:, 0] <= camera.width - 1) & (uv[:, 1] >= 0) & (uv[:, 1] <= camera.height - 1)
    return bgr, uv, ok & front


def render_board_depth(camera: CameraModel, T_cam_board: Pose, *, size_mm: tuple[float, float],
                       noise_mm: float = 0.0, rng: np.random.Generator | None = None) -> np.ndarray:
    """Aligned depth (uint16 mm, z convention, 0 = invalid) of the board rectangle only.

    ``size_mm`` is the board's (width, height) from its frame origin; noise is Gaussian in mm.
    """
    if rng is None:
        rng = np.random.default_rng(0)
    R = np.asarray(T_cam_board.R, dtype=np.float64)
    t = np.asarray(T_cam_board.t, dtype=np.float64)
    xy = _normalised_rays(camera).astype(np.float64)
    n = R[:, 2]
    denom = n[0] * xy[..., 0] + n[1] * xy[..., 1] + n[2]
    with np.errstate(divide="ignore", invalid="ignore"):
        z = (n @ t) / denom
    z = np.where(np.isfinite(z), z, -1.0)
    P = np.concatenate([xy * z[..., None], z[..., None]], axis=-1) - t
    b = P @ R  # board-frame coordinates (R^T p for each pixel)
    inside = np.isfinite(z) & (z > 0) & (b[..., 0] >= 0) & (b[..., 0] <= size_mm[0]) \
        & (b[..., 1] >= 0) & (b[..., 1] <= size_mm[1])
    if noise_mm > 0:
        z = z + rng.normal(0.0, noise_mm, size=z.shape)
    return np.where(inside, np.clip(np.round(z), 0, 65535), 0).astype(np.uint16)


def render_table_depth(camera: CameraModel, T_cam_table: Pose, *, table_size_mm: tuple[float, float],
                       noise_mm: float = 0.0, rng: np.random.Generator | None = None) -> np.ndarray:
    """Aligned depth (uint16 mm) of the bare table top (z = 0 of the table frame, centred)."""
    w, h = table_size_mm
    corner = Pose(np.eye(3), np.array([-w / 2.0, -h / 2.0, 0.0]))  # the rectangle's origin at a table corner
    return render_board_depth(camera, T_cam_table @ corner, size_mm=(w, h), noise_mm=noise_mm, rng=rng)

