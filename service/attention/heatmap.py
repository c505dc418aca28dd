"""The projected attention heatmap of seed 000 (Section 2.1, Algorithm 1's last steps).

Weighted map points are projected into any camera of the rig (z-buffered so a far point never
paints over a near one), turned into a continuous map by dilation and Gaussian blur, and
multiplied with bottom-up saliency of that camera's image (frequency-tuned colour contrast by
default, OpenCV's spectral residual from opencv-contrib as the alternative).

The dilation closes only the holes between splatted voxels (radius: half a voxel's footprint at
the points' median depth), so the looked-at object's heat does not bleed onto the table around
it; with per-point object labels each point of an object moves half way to the object's highest
weight (an object is looked at as a whole, as seed 001 decides per object). Colour contrast
(:func:`colour_contrast_saliency`) is the default saliency because it lights each object over
its whole surface, also an object whose luminance is close to the table's (docs/decisions.md).
"""

from __future__ import annotations

import logging

import cv2
import numpy as np

from gazetable.core.camera import CameraModel
from gazetable.core.geometry import Pose

logger = logging.getLogger(__name__)


def object_max_weights(weights: np.ndarray, labels: np.ndarray | None, *, share: float = 1.0) -> np.ndarray:
    """Each labelled point (label >= 0) moves ``share`` of the way from its own weight to the highest
    weight of its object (1: the object's maximum everywhere); unlabelled points keep theirs."""
    w = np.asarray(weights, dtype=np.float32).reshape(-1)
    if labels is None:
        return w
    lab = np.asarray(labels, dtype=np.int64).reshape(-1)
    if lab.shape != w.shape:
        raise ValueError(f"labels: expected {w.shape[0]} entries, got {lab.shape[0]}")
    ok = lab >= 0
    if not ok.any():
        return w
    top = np.zeros(int(lab[ok].max()) + 1, dtype=np.float32)
    np.maximum.at(top, lab[ok], np.nan_to_num(w[ok], nan=0.0))
    out = w.copy()
    out[ok] = (1.0 - share) * w[ok] + share * top[lab[ok]]
    return out


def splat_radius_px(camera: CameraModel, depth_mm: float, splat_mm: float) -> int:
    """Dilation radius that closes the gaps between voxels of ``splat_mm`` seen at ``depth_mm``."""
    if not np.isfinite(depth_mm) or depth_mm <= 0:
        return 1
    return int(max(1, round(0.5 * max(camera.fx, camera.fy) * splat_mm / depth_mm)))


def _project(points_mm: np.ndarray, weights: np.ndarray, camera: CameraModel, T_table_cam: Pose, *,
             zbuffer_tol_mm: float = 30.0) -> tuple[np.ndarray, float]:
    """(sparse weight image, median camera depth of the drawn points in mm, NaN if none)."""
    img = np.zeros((camera.height, camera.width), dtype=np.float32)
    pts = np.asarray(points_mm, dtype=np.float64).reshape(-1, 3)
    w = np.asarray(weights, dtype=np.float32).reshape(-1)
    if pts.shape[0] == 0:
        return img, float("nan")
    p_cam = T_table_cam.inverse().apply(pts)
    uv, front = camera.project(p_cam)
    u = np.round(uv[:, 0]).astype(np.int64)
    v = np.round(uv[:, 1]).astype(np.int64)
    ok = front & (u >= 0) & (u < camera.width) & (v >= 0) & (v < camera.height) & np.isfinite(w)
    u, v, z, w = u[ok], v[ok], p_cam[ok, 2], w[ok]
    flat = v * camera.width + u
    zb = np.full(camera.width * camera.height, np.inf)
    np.minimum.at(zb, flat, z)
    near = z <= zb[flat] + zbuffer_tol_mm  # weights of points behind the visible surface are dropped
    np.maximum.at(img.reshape(-1), flat[near], w[near])
    return img, float(np.median(z[near])) if near.any() else float("nan")


def densify(sparse: np.ndarray, *, dilate_px: int = 5, blur_sigma_px: float = 6.0) -> np.ndarray:
    """Seed 000: dilation then filtering turns projected points into a continuous map in [0, 1]."""
    k = cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (2 * dilate_px + 1, 2 * dilate_px + 1))
    m = cv2.dilate(sparse.astype(np.float32), k)
    m = cv2.GaussianBlur(m, (0, 0), blur_sigma_px)
    top = float(m.max())
    return m / top if top > 0 else m


def spectral_residual_saliency(image_bgr: np.ndarray) -> np.ndarray | None:
    """OpenCV's spectral residual (Hou & Zhang 2007) on the grey image, blurred, in [0, 1]; None on failure.

    Grey only: a yellow box on a beige table has little luminance contrast and comes out dark,
    while the table's corners and edges are its brightest spots (box scenes of seeds 7-8)."""
    ok, m = cv2.saliency.StaticSaliencySpectralResidual_create().computeSaliency(image_bgr)
    if not ok:
        return None
    m = cv2.GaussianBlur(m.astype(np.float32), (0, 0), 3.0)
    top = float(m.max())
    return m / top if top > 0 else np.ones_like(m)


def colour_contrast_saliency(image_bgr: np.ndarray, *, downscale: int = 2) -> np.ndarray:
    """Frequency-tuned saliency (Achanta et al. 2009): each pixel's Lab distance from the image's
    mean colour after a slight blur, in [0, 1] (H, W) float32.

    Toys on a table differ from the table's colour (hue or lightness) over their whole surface,
    not only at their edges, so every object comes out about evenly salient; the spectral
    residual instead ranks edges and corners first. On the box scenes (seeds 7-8, 96 rays) the
    full heatmap's PR-AUC: spectral residual 0.426, this 0.594 (floor 0.3).
    ``downscale``: computed on an area-averaged image this many times smaller (the average is
    the blur) and resized back: 1.3 ms CPU at 640x400 instead of 4.5-6 ms at full size (1 px
    Gaussian blur), the same PR-AUC to 0.001 on box scenes and the rendered demo."""
    ch = image_bgr.shape[2] if image_bgr.ndim == 3 else 1
    img = np.ascontiguousarray(image_bgr[:, :, :3]) if ch >= 3 else cv2.cvtColor(
        np.ascontiguousarray(image_bgr.reshape(image_bgr.shape[:2])), cv2.COLOR_GRAY2BGR)
    if img.dtype != np.uint8:
        img = np.clip(img, 0, 255).astype(np.uint8)
    h, w = img.shape[:2]
    k = max(1, min(int(downscale), h // 8, w // 8))  # tiny images: full size
    small = cv2.resize(img, (w // k, h // k), interpolation=cv2.INTER_AREA) if k > 1 else \
        cv2.GaussianBlur(img, (0, 0), 1.0)
    # OpenCV's 8-bit Lab (L x 2.55, a and b + 128): faster than float Lab, and lightness counting
    # 2.55x the colour axes scored as well (box scenes seeds 7-8: 0.593 vs 0.591 in true Lab)
    lab = cv2.cvtColor(small, cv2.COLOR_BGR2Lab).astype(np.float32)
    diff = lab - np.asarray(cv2.mean(lab)[:3], np.float32)
    # squared distance summed over the 3 channels by one matrix row (no (H, W, 3) reduction in numpy)
    m = np.sqrt(cv2.transform(diff * diff, np.ones((1, 3), np.float32))).reshape(small.shape[:2])
    if m.shape != (h, w):
        m = cv2.resize(m, (w, h), interpolation=cv2.INTER_LINEAR)
    top = float(m.max())
    return m / top if top > 0 else np.ones_like(m)


SALIENCY_METHODS = ("contrast", "spectral")


def saliency_map(image_bgr: np.ndarray, *, method: str = "contrast") -> np.ndarray:
    """Bottom-up saliency in [0, 1] (H, W) float32; uniform if the image is unusable.

    ``method``: "contrast" (:func:`colour_contrast_saliency`, the default) or "spectral"
    (:func:`spectral_residual_saliency`, the first waves' map)."""
    if method not in SALIENCY_METHODS:
        raise ValueError(f"saliency method must be one of {SALIENCY_METHODS}, got {method!r}")
    if image_bgr is None or image_bgr.ndim != 3 or image_bgr.size == 0:
        return np.ones(image_bgr.shape[:2] if image_bgr is not None and image_bgr.ndim >= 2 else (1, 1), np.float32)
    m = colour_contrast_saliency(image_bgr) if method == "contrast" else spectral_residual_saliency(image_bgr)
    if m is None or not np.isfinite(m).all():
        logger.warning("saliency failed on a %s image; using uniform saliency", image_bgr.shape)
        return np.ones(image_bgr.shape[:2], np.float32)
    return m.astype(np.float32, copy=False)


def attention_heatmap(points_mm: np.ndarray, weights: np.ndarray, camera: CameraModel, T_table_cam: Pose, *,
                      image_bgr: np.ndarray | None = None, dilate_px: int | None = None, splat_mm: float = 5.0,
                      blur_sigma_px: float = 6.0, saliency_floor: float = 0.1, saliency_method: str = "contrast",
                      labels: np.ndarray | None = None, object_share: float = 0.5) -> np.ndarray:
    """The full heatmap for one camera: projected, densified, times saliency when an image is given.

    ``dilate_px`` None: from the map's voxel size ``splat_mm`` (:func:`splat_radius_px`).
    ``labels`` (per point, -1 = none): each object's points move ``object_share`` of the way to the
    object's highest weight (:func:`object_max_weights`).
    ``saliency_floor`` keeps a low-saliency but looked-at region from vanishing (saliency modulates).
    ``saliency_method``: see :func:`saliency_map`.
    """
    sparse, depth_mm = _project(points_mm, object_max_weights(weights, labels, share=object_share), camera,
                                T_table_cam)
    radius = dilate_px if dilate_px is not None else splat_radius_px(camera, depth_mm, splat_mm)
    dense = densify(sparse, dilate_px=radius, blur_sigma_px=blur_sigma_px)
    if image_bgr is None:
        return dense
    sal = saliency_map(image_bgr, method=saliency_method)
    if sal.shape != dense.shape:
        sal = cv2.resize(sal, (dense.shape[1], dense.shape[0]))
    out = dense * (saliency_floor + (1 - saliency_floor) * sal)
    top = float(out.max())
    return out / top if top > 0 else out


def mean_in_boxes(sal: np.ndarray, boxes_px: np.ndarray) -> np.ndarray:
    """Mean of a map inside integer boxes (N, 4: u0, v0, u1, v1) via an integral image (vectorised)."""
    ii = cv2.integral(sal.astype(np.float64))
    b = np.asarray(boxes_px, dtype=np.int64).reshape(-1, 4)
    h, w = sal.shape
    u0, v0 = np.clip(b[:, 0], 0, w), np.clip(b[:, 1], 0, h)
    u1, v1 = np.clip(b[:, 2], 0, w), np.clip(b[:, 3], 0, h)
    area = np.maximum((u1 - u0) * (v1 - v0), 0)
    s = ii[v1, u1] - ii[v0, u1] - ii[v1, u0] + ii[v0, u0]
    return np.where(area > 0, s / np.maximum(area, 1), 0.0)
