"""Seed 000's visibility cone (Eq. 4) and occlusion (Eq. 5, Algorithm 1), as issue 5 defines them.

With eye point p and unit sightline d, a map point q has a(q) = (q - p).d (distance along) and
l(q) = |q - p - a(q) d| (distance across). Visible set S: a > 0 and max(l - r, 0) < tan(eps) a.
A point q of S is hidden when some s of S is nearer (a(s) < a(q)) and q lies inside the cone of
half-angle theta with apex s and axis d: |w(q) - w(s)| < tan(theta) (a(q) - a(s)), where w is the
2-D offset across d. The decision is taken on the original S (order independent).

Two implementations of the occlusion test:
- :func:`occluded_reference`: the definition, pairwise, in blocks (O(N^2)); the ground truth.
- :func:`occluded_fast`: an orthographic buffer across d holding the lower envelope of the
  occluders' cones, F(w) = min_s a(s) + |w - w(s)| / tan(theta) (exact splats at the cell
  corners around each point, then a 5x5 chamfer min-plus propagation); q is hidden when
  F(w(q)) < a(q), F read back by bilinear interpolation.
  O(N + cells * reach); a few milliseconds at 200k points.
"""

from __future__ import annotations

import logging
import math

import cv2
import numpy as np

logger = logging.getLogger(__name__)

_MAX_CELLS = 384  # per side of the fast buffer: bounds memory and time for wide cones
_MAX_REACH_CELLS = 48  # chamfer iterations; beyond it the cell grows


def _basis(d: np.ndarray) -> np.ndarray:
    """Rows: d and two unit vectors across it (a right-handed frame)."""
    d = np.asarray(d, dtype=np.float64).reshape(3)
    n = np.linalg.norm(d)
    if not np.isfinite(n) or n < 1e-9:
        raise ValueError(f"sightline direction {d.tolist()} is not a finite non-zero vector")
    d = d / n
    helper = np.array([0.0, 0.0, 1.0]) if abs(d[2]) < 0.9 else np.array([1.0, 0.0, 0.0])
    e1 = np.cross(d, helper)
    e1 /= np.linalg.norm(e1)
    e2 = np.cross(d, e1)
    return np.stack([d, e1, e2])


def sightline_coords(points_mm: np.ndarray, eye_mm: np.ndarray, direction: np.ndarray) -> np.ndarray:
    """(N, 3) columns a (along d), w1, w2 (across d), float32 for speed."""
    B = _basis(direction).astype(np.float32)
    v = np.asarray(points_mm, dtype=np.float32).reshape(-1, 3) - np.asarray(eye_mm, dtype=np.float32).reshape(3)
    return v @ B.T


def visible_mask(points_mm: np.ndarray, eye_mm: np.ndarray, direction: np.ndarray, *,
                 epsilon_deg: float, radius_mm: float = 0.0) -> np.ndarray:
    """Seed 000 Eq. (4): points inside the visibility cone (bool (N,)). NaN points are never visible."""
    c = sightline_coords(points_mm, eye_mm, direction)
    a = c[:, 0]
    lat = np.sqrt(c[:, 1] ** 2 + c[:, 2] ** 2)
    with np.errstate(invalid="ignore"):
        return (a > 0) & (np.maximum(lat - radius_mm, 0.0) < math.tan(math.radians(epsilon_deg)) * a)


def occluded_reference(points_mm: np.ndarray, eye_mm: np.ndarray, direction: np.ndarray, *,
                       theta_deg: float, block: int = 512, gap_mm: float = 0.0) -> np.ndarray:
    """The occlusion definition, pairwise in blocks of ``block`` x N (bool (N,) hidden).

    ``points_mm`` must already be the visible set S. ``gap_mm`` > 0 moves each occluder's cone
    apex back by that much along d (|dw| < tan(theta) (da - gap)): on a voxel map a surface
    otherwise hides itself wherever d nearly lines up with a lattice diagonal.
    """
    c = sightline_coords(points_mm, eye_mm, direction).astype(np.float64)
    n = c.shape[0]
    tan_t = math.tan(math.radians(theta_deg))
    hidden = np.zeros(n, dtype=bool)
    a_all, w_all = c[:, 0], c[:, 1:]
    for i0 in range(0, n, block):  # blocks over q; every s at once, vectorised
        a_q = a_all[i0:i0 + block, None]
        w_q = w_all[i0:i0 + block]
        da = a_q - a_all[None, :] - gap_mm
        dw2 = ((w_q[:, None, 0] - w_all[None, :, 0]) ** 2 + (w_q[:, None, 1] - w_all[None, :, 1]) ** 2)
        # |w_q - w_s| < tan(theta) (a_q - a_s) with a_s < a_q; squared, both sides positive
        hit = (da > 0) & (dw2 < (tan_t * da) ** 2)
        hidden[i0:i0 + block] = hit.any(axis=1)
    return hidden


def occluded_fast(points_mm: np.ndarray, eye_mm: np.ndarray, direction: np.ndarray, *,
                  theta_deg: float, cell_mm: float = 2.0, gap_mm: float = 0.0) -> np.ndarray:
    """Fast occlusion through a chamfer-propagated orthographic depth buffer (bool (N,) hidden).

    Each point writes its exact cone value a_s + |c - w_s| / tan(theta) at the four cell centres c
    around it (no snapping of occluders); a 5x5 chamfer min-plus pass spreads the cones further;
    each point reads the envelope back by bilinear interpolation. A cone is convex, so the
    interpolated value of a point's own cone is never below its own a: no self-occlusion margin
    is needed, and the remaining error is second order in the cell size.
    """
    c = sightline_coords(points_mm, eye_mm, direction)
    n = c.shape[0]
    if n == 0:
        return np.zeros(0, dtype=bool)
    tan_t = math.tan(math.radians(theta_deg))
    inv_t = np.float32(1.0 / tan_t)
    # contiguous float32 columns: ufunc.at and reductions take their fast paths only so
    a = np.ascontiguousarray(c[:, 0])
    w1, w2 = np.ascontiguousarray(c[:, 1]), np.ascontiguousarray(c[:, 2])
    lo1, lo2 = float(w1.min()), float(w2.min())
    span = max(float(w1.max()) - lo1, float(w2.max()) - lo2)
    depth_span = float(a.max() - a.min())
    h = max(cell_mm, span / (_MAX_CELLS - 2), tan_t * depth_span / _MAX_REACH_CELLS, 1e-3)
    g1 = (w1 - np.float32(lo1)) * np.float32(1.0 / h)  # continuous cell coordinates; centres at integers
    g2 = (w2 - np.float32(lo2)) * np.float32(1.0 / h)
    i1, i2 = g1.astype(np.int32), g2.astype(np.int32)  # >= 0, so truncation is floor
    f1, f2 = g1 - i1.astype(np.float32), g2 - i2.astype(np.float32)  # in [0, 1), float32
    rows = int(i1.max()) + 2
    cols = int(i2.max()) + 2
    buf = np.full(rows * cols, np.float32(1e9), dtype=np.float32)
    base = i1 * cols + i2
    corners = ((0, 0), (0, 1), (1, 0), (1, 1))
    hf = np.float32(h) * inv_t
    for di, dj in corners:  # four exact splats per point
        dist = np.sqrt((f1 - np.float32(di)) ** 2 + (f2 - np.float32(dj)) ** 2)
        np.minimum.at(buf, base + (di * cols + dj), a + dist * hf)
    F = buf.reshape(rows, cols)
    c_axis = np.float32(h / tan_t)
    c_diag = np.float32(h * math.sqrt(2.0) / tan_t)
    c_knight = np.float32(h * math.sqrt(5.0) / tan_t)
    cross = cv2.getStructuringElement(cv2.MORPH_CROSS, (3, 3))
    square = np.ones((3, 3), np.uint8)
    # knight moves make it a 5x5 chamfer: within ~2 % of Euclidean instead of 8 % (octagonal)
    knight = np.array([[0, 1, 0, 1, 0], [1, 0, 0, 0, 1], [0, 0, 0, 0, 0], [1, 0, 0, 0, 1], [0, 1, 0, 1, 0]], np.uint8)
    reach = int(math.ceil(tan_t * depth_span / h)) + 1
    for it in range(reach):
        e_ax = cv2.erode(F, cross, borderType=cv2.BORDER_CONSTANT, borderValue=1e9) + c_axis
        e_dg = cv2.erode(F, square, borderType=cv2.BORDER_CONSTANT, borderValue=1e9) + c_diag
        e_kn = cv2.erode(F, knight, borderType=cv2.BORDER_CONSTANT, borderValue=1e9) + c_knight
        F_new = np.minimum(np.minimum(F, e_kn), np.minimum(e_ax, e_dg))
        done = it % 8 == 7 and np.array_equal(F_new, F)  # converged early (short depth range)
        F = F_new
        if done:
            break
    Ff = F.reshape(-1)
    fx, fy = f1, f2
    env = ((1 - fx) * (1 - fy) * Ff[base] + (1 - fx) * fy * Ff[base + 1]
           + fx * (1 - fy) * Ff[base + cols] + fx * fy * Ff[base + cols + 1])
    return env < a - np.float32(gap_mm) - np.float32(1e-3) * inv_t


def gaussian_weights(points_mm: np.ndarray, eye_mm: np.ndarray, direction: np.ndarray, *,
                     sigma_deg: float) -> np.ndarray:
    """Weights in [0, 1] by the angle between (q - p) and d: exp(-angle^2 / (2 sigma^2))."""
    c = sightline_coords(points_mm, eye_mm, direction)
    ang = np.degrees(np.arctan2(np.sqrt(c[:, 1] ** 2 + c[:, 2] ** 2), c[:, 0]))
    s = max(float(sigma_deg), 1e-3)
    with np.errstate(invalid="ignore"):
        wgt = np.exp(-0.5 * (ang / s) ** 2)
    return np.nan_to_num(wgt, nan=0.0).astype(np.float32)


def attended_points(points_mm: np.ndarray, eye_mm: np.ndarray, direction: np.ndarray, *,
                    epsilon_deg: float, theta_deg: float, sigma_deg: float, radius_mm: float = 0.0,
                    occlusion: bool = True, gap_mm: float = 0.0) -> np.ndarray:
    """Per-point attention weight (N,): Gaussian weight inside the cone, 0 if outside or hidden."""
    pts = np.asarray(points_mm, dtype=np.float64).reshape(-1, 3)
    out = np.zeros(pts.shape[0], dtype=np.float32)
    vis = visible_mask(pts, eye_mm, direction, epsilon_deg=epsilon_deg, radius_mm=radius_mm)
    idx = np.flatnonzero(vis)
    if idx.size == 0:
        return out
    sub = pts[idx]
    keep = np.ones(idx.size, dtype=bool)
    if occlusion:
        keep = ~occluded_fast(sub, eye_mm, direction, theta_deg=theta_deg, gap_mm=gap_mm)
    out[idx[keep]] = gaussian_weights(sub[keep], eye_mm, direction, sigma_deg=sigma_deg)
    return out
