"""Seed 000's visibility cone (Eq. 4) and occlusion (Eq. 5, Algorithm 1), as issue 5 defines them.

With eye point p and unit sightline d, a map point q has a(q) = (q - p).d (distance along) and
l(q) = |q - p - a(q) d| (distance across). Visible set S: a > 0 and max(l - r, 0) < tan(eps) a.
A point q of S is hidden when some s of S is nearer (a(s) < a(q)) and q lies inside the cone of
half-angle theta with apex s and axis d: |w(q) - w(s)| < tan(theta) (a(q) - a(s)), where w is the
2-D offset across d. The decision is taken on the original S (order independent).

Two implementations of the occlusion test:
- :func:`occluded_reference`: the definition, pairwise, in blocks (O(N^2)); the ground truth.
- :func:`occluded_fast`: an orthographic buffer across d holding the lower envelope of the
  occluders' cones, F(w) = min_s a(s) + |w - w(s)| / tan(theta) (see envelope.py: exact splats,
  fine 5x5 chamfer, coarse level for the long reach); q is hidden when F(w(q)) < a(q), F read
  back by bilinear interpolation. O(N + cells); milliseconds at 200k points.

Self-occlusion: both take ``labels`` (one int per point, -1 = none). An occluder never hides a
point with its own label (>= 0), so an object's near face does not shadow its own top and sides
where the orthographic cone along d grazes them; other objects and the background still do.
The fast version keeps, per cell, the best envelope of the unlabelled points and the best two
from different labels, so a point reads the best envelope of everything but its own object.
"""

from __future__ import annotations

import logging
import math
from collections.abc import Callable

import cv2
import numpy as np

from gazetable.service.attention.envelope import FAR, cone_envelope

logger = logging.getLogger(__name__)

_MAX_CELLS = 768  # per side of the fast buffer: bounds memory and time for wide cones
_MAX_REACH_CELLS = 256  # bounds the coarse chamfer passes; beyond it the cell grows
_ROW = 1024  # points per row of the remap map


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


def _coord_columns(points_mm: np.ndarray, eye_mm: np.ndarray, direction: np.ndarray) -> list[np.ndarray]:
    """a, w1, w2 as contiguous float32 arrays.

    Column arithmetic, not ``v @ B.T``: an (N, 3) x (3, 3) BLAS product takes ~20 ms at 200k
    points on this machine against ~2 ms here."""
    B = _basis(direction)
    P = np.asarray(points_mm).reshape(-1, 3)
    off = B @ np.asarray(eye_mm, dtype=np.float64).reshape(3)
    x, y, z = P[:, 0], P[:, 1], P[:, 2]
    return [np.ascontiguousarray(x * B[i, 0] + y * B[i, 1] + z * B[i, 2] - off[i], dtype=np.float32)
            for i in range(3)]


def sightline_coords(points_mm: np.ndarray, eye_mm: np.ndarray, direction: np.ndarray) -> np.ndarray:
    """(N, 3) columns a (along d), w1, w2 (across d), float32 for speed."""
    return np.stack(_coord_columns(points_mm, eye_mm, direction), axis=1)


def visible_mask(points_mm: np.ndarray, eye_mm: np.ndarray, direction: np.ndarray, *,
                 epsilon_deg: float, radius_mm: float = 0.0) -> np.ndarray:
    """Seed 000 Eq. (4): points inside the visibility cone (bool (N,)). NaN points are never visible."""
    c = sightline_coords(points_mm, eye_mm, direction)
    a = c[:, 0]
    lat = np.sqrt(c[:, 1] ** 2 + c[:, 2] ** 2)
    with np.errstate(invalid="ignore"):
        return (a > 0) & (np.maximum(lat - radius_mm, 0.0) < math.tan(math.radians(epsilon_deg)) * a)


def _check_labels(labels: np.ndarray | None, n: int) -> np.ndarray | None:
    if labels is None:
        return None
    lab = np.asarray(labels).reshape(-1)
    if lab.shape[0] != n or not np.issubdtype(lab.dtype, np.integer):
        raise ValueError(f"occlusion labels must be {n} integers (one per point), got {lab.dtype} {lab.shape}")
    return lab.astype(np.int64, copy=False)


def occluded_reference(points_mm: np.ndarray, eye_mm: np.ndarray, direction: np.ndarray, *,
                       theta_deg: float, block: int = 512, gap_mm: float = 0.0,
                       labels: np.ndarray | None = None) -> np.ndarray:
    """The occlusion definition, pairwise in blocks of ``block`` x N (bool (N,) hidden).

    ``points_mm`` must already be the visible set S. ``gap_mm`` > 0 moves each occluder's cone
    apex back by that much along d (|dw| < tan(theta) (da - gap)): on a voxel map a surface
    otherwise hides itself wherever d nearly lines up with a lattice diagonal. ``labels``: an
    occluder never hides a point with the same label >= 0 (see the module doc).
    """
    c = sightline_coords(points_mm, eye_mm, direction).astype(np.float64)
    n = c.shape[0]
    lab = _check_labels(labels, n)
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
        if lab is not None:
            lq = lab[i0:i0 + block, None]
            hit &= (lq < 0) | (lq != lab[None, :])
        hidden[i0:i0 + block] = hit.any(axis=1)
    return hidden


def occluded_fast(points_mm: np.ndarray, eye_mm: np.ndarray, direction: np.ndarray, *,
                  theta_deg: float, cell_mm: float | None = None, gap_mm: float = 0.0,
                  labels: np.ndarray | None = None) -> np.ndarray:
    """Fast occlusion through the cone envelope buffer of envelope.py (bool (N,) hidden).

    Same meaning as :func:`occluded_reference` (``gap_mm``, ``labels``). The buffer's cells are
    ``cell_mm`` wide (default 1 mm up to 50k points, where the cells dominate the cost anyway and
    sparse cones need them: agreement 99.3-99.7 % instead of 98.7-99.4 % at 1.5 mm; 1.5 mm above),
    coarser only when the cloud spans more than _MAX_CELLS - 2 cells across d. Per-point
    passes go through OpenCV (cv2.transform for the coordinates, cv2.remap for the bilinear
    read, which quantises the weights to 1/32 cell: ~0.3 mm along d): numpy's strided (N, 3)
    arithmetic and 4-way gathers cost several times more.
    """
    pts = np.asarray(points_mm).reshape(-1, 3)
    n = pts.shape[0]
    if n == 0:
        return np.zeros(0, dtype=bool)
    lab = _check_labels(labels, n)
    if cell_mm is None:
        cell_mm = 1.0 if n <= 50_000 else 1.5
    # padded to whole rows of 1024 with copies of point 0 (remap takes < 32767 per side)
    npad = -(-n // _ROW) * _ROW
    P = np.empty((npad, 1, 3), np.float32)
    P[:n, 0] = pts
    P[n:, 0] = pts[0]
    if not np.isfinite(P.sum()):  # one pass; any NaN or inf makes the sum non-finite
        raise ValueError("occlusion points must be finite (take the visible set S first)")
    B = _basis(direction)
    off = B @ np.asarray(eye_mm, dtype=np.float64).reshape(3)
    c = cv2.transform(P, np.c_[B, -off]).reshape(npad, 3)  # a, w1, w2
    tan_t = math.tan(math.radians(theta_deg))
    # per column: numpy's axis-0 reduce over (N, 3) is ~10x slower here, cv2.reduce ~3x
    lo = np.array([c[:, k].min() for k in range(3)], dtype=np.float64)
    hi = np.array([c[:, k].max() for k in range(3)], dtype=np.float64)
    span = max(float(hi[1] - lo[1]), float(hi[2] - lo[2]))
    a_lo, a_hi = float(lo[0]), float(hi[0])
    h = max(cell_mm, span / (_MAX_CELLS - 2), tan_t * (a_hi - a_lo) / _MAX_REACH_CELLS, 1e-3)
    # continuous cell coordinates (x = across-2 = column, y = across-1 = row), one cell of margin
    M = np.stack([B[2] / h, B[1] / h])
    moff = np.array([(-off[2] - lo[2]) / h + 1.0, (-off[1] - lo[1]) / h + 1.0])
    g = cv2.transform(P, np.c_[M, moff])  # (npad, 1, 2) float32: a remap map as it is
    gx, gy = g[:n, 0, 0], g[:n, 0, 1]
    ix, iy = gx.astype(np.int32), gy.astype(np.int32)  # floor: coordinates are >= 1
    fx, fy = gx - ix.astype(np.float32), gy - iy.astype(np.float32)
    rows, cols = int(iy.max()) + 3, int(ix.max()) + 3
    cell = iy * cols + ix
    a = c[:n, 0]
    step = h / tan_t

    def reach(a_min: float) -> int:
        return int(math.ceil(tan_t * (a_hi - a_min) / h)) + 1

    if lab is None or bool(np.all(lab < 0)):
        F = cone_envelope(cell, fy, fx, a, shape=(rows, cols), step=step, reach_cells=reach(a_lo))
        env = cv2.remap(F, g.reshape(-1, _ROW, 2), None, cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT,
                        borderValue=float(FAR)).reshape(-1)[:n]
    else:
        env = _labelled_envelope(cell, fy, fx, a, lab, rows, cols, step, reach)
    return env < a - np.float32(gap_mm) - np.float32(1e-3 / tan_t)


def _labelled_envelope(cell: np.ndarray, f1: np.ndarray, f2: np.ndarray, a: np.ndarray, lab: np.ndarray,
                       rows: int, cols: int, step: float, reach: Callable[[float], int]) -> np.ndarray:
    """Per point: the envelope of all cones except those of its own label (see the module doc)."""
    free = lab < 0
    ci, cj = cell // cols, cell % cols
    if np.any(free):
        F_free = cone_envelope(cell[free], f1[free], f2[free], a[free], shape=(rows, cols), step=step,
                               reach_cells=reach(float(a[free].min()))).reshape(-1)
    else:
        F_free = np.full(rows * cols, FAR, np.float32)
    m1 = np.full((rows, cols), FAR, np.float32)  # best labelled envelope, its label, best of other labels
    l1 = np.full((rows, cols), -1, np.int64)
    m2 = np.full((rows, cols), FAR, np.float32)
    order = np.argsort(lab, kind="stable")
    uniq, starts = np.unique(lab[order], return_index=True)
    bounds = np.r_[starts, lab.size]
    for k, L in enumerate(uniq):
        if L < 0:
            continue
        sel = order[bounds[k]:bounds[k + 1]]
        r = reach(float(a[sel].min()))
        r0, c0 = max(int(ci[sel].min()) - r - 1, 0), max(int(cj[sel].min()) - r - 1, 0)
        r1, c1 = min(int(ci[sel].max()) + r + 2, rows), min(int(cj[sel].max()) + r + 2, cols)
        FL = cone_envelope((ci[sel] - r0) * (c1 - c0) + (cj[sel] - c0), f1[sel], f2[sel], a[sel],
                           shape=(r1 - r0, c1 - c0), step=step, reach_cells=r)
        v1, vl, v2 = m1[r0:r1, c0:c1], l1[r0:r1, c0:c1], m2[r0:r1, c0:c1]  # views: updated in place
        better = FL < v1
        np.copyto(v2, np.where(better, v1, np.minimum(v2, FL)))
        np.copyto(v1, np.where(better, FL, v1))
        np.copyto(vl, np.where(better, L, vl))
    G = np.minimum(F_free, m1.reshape(-1))  # for points of another label than l1
    H = np.minimum(F_free, m2.reshape(-1))  # for points of label l1
    l1f = l1.reshape(-1)
    base = cell
    corner = [np.where(l1f[b] == lab, H[b], G[b]) for b in (base, base + 1, base + cols, base + cols + 1)]
    return (1 - f1) * ((1 - f2) * corner[0] + f2 * corner[1]) + f1 * ((1 - f2) * corner[2] + f2 * corner[3])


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
                    occlusion: bool = True, gap_mm: float = 0.0,
                    labels: np.ndarray | None = None) -> np.ndarray:
    """Per-point attention weight (N,): Gaussian weight inside the cone, 0 if outside or hidden.

    ``labels`` (one int per point, -1 = none, e.g. the object each map point belongs to) keep an
    object from occluding itself."""
    pts = np.asarray(points_mm, dtype=np.float64).reshape(-1, 3)
    out = np.zeros(pts.shape[0], dtype=np.float32)
    vis = visible_mask(pts, eye_mm, direction, epsilon_deg=epsilon_deg, radius_mm=radius_mm)
    idx = np.flatnonzero(vis)
    if idx.size == 0:
        return out
    sub = pts[idx]
    keep = np.ones(idx.size, dtype=bool)
    if occlusion:
        lab = _check_labels(labels, pts.shape[0])
        keep = ~occluded_fast(sub, eye_mm, direction, theta_deg=theta_deg, gap_mm=gap_mm,
                              labels=None if lab is None else lab[idx])
    out[idx[keep]] = gaussian_weights(sub[keep], eye_mm, direction, sigma_deg=sigma_deg)
    return out
