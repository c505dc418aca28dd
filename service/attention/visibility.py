"""Seed 000's visibility cone (Eq. 4) and occlusion (Eq. 5, Algorithm 1), as issue 5 defines them.

With eye point p and unit sightline d, a map point q has a(q) = (q - p).d (distance along) and
l(q) = |q - p - a(q) d| (distance across). Visible set S: a > 0 and max(l - r, 0) < tan(eps) a.
A point q of S is hidden when some s of S is nearer (a(s) < a(q)) and q lies inside the cone of
half-angle theta with apex s and axis d: |w(q) - w(s)| < tan(theta) (a(q) - a(s)), where w is the
2-D offset across d. The decision is taken on the original S (order independent).

Three implementations of the occlusion test:
- :func:`occluded_reference`: the definition, pairwise, in blocks (O(N^2)); the ground truth.
- :func:`occluded_exact`: the same arithmetic on the candidate pairs only: no occluding pair is
  farther apart across d than R = tan(theta) (max a - min a - gap), so points are hashed into
  cells of side >= R and only the 3x3 neighbouring cells are paired (per depth slab, with the
  slab's own R). Identical results to the
  reference; its cost grows with the pairs, so it serves small or short-reach sets (the
  stage's cone holds ~100-1300 map points: ~1 ms, and the answer is exact).
- :func:`occluded_fast`: :func:`occluded_exact` while the pairs stay few (exact_max_pairs_limit),
  else an orthographic buffer across d holding the lower envelope of the
  occluders' cones, F(w) = min_s a(s) + |w - w(s)| / tan(theta) (occlusion_buffer.py and
  envelope.py: exact splats, a uint16 5x5 chamfer pyramid for the long reach); q is hidden when
  F(w(q)) < a(q), F read back by bilinear interpolation. O(N + cells); ~2 ms at 5k-20k points,
  ~5 ms at 200k.

Self-occlusion: both take ``labels`` (one int per point, -1 = none). An occluder never hides a
point with its own label (>= 0), so an object's near face does not shadow its own top and sides
where the orthographic cone along d grazes them; other objects and the background still do.
The fast version keeps, per cell, the best envelope of the unlabelled points and the best two
from different labels, so a point reads the best envelope of everything but its own object.
"""

from __future__ import annotations

import logging
import math

import numpy as np

from gazetable.service.attention import envelope
from gazetable.service.attention.occlusion_buffer import occluded_buffer

logger = logging.getLogger(__name__)

_EXACT_MAX_POINTS = 6000  # above this the pair count alone is not worth estimating
# candidate pairs up to which the exact version is taken: about the buffer's cost (~1-2.5 ms at
# 1k-20k points): the numpy pair arrays ~15-20 ns a pair, the C kernel ~1.4 ns (2026-12-20)
_EXACT_MAX_PAIRS = 150_000
_EXACT_MAX_PAIRS_NATIVE = 600_000


def exact_max_pairs_limit() -> int:
    """The candidate-pair limit of the exact path for the code that runs (C kernels or numpy)."""
    return _EXACT_MAX_PAIRS_NATIVE if envelope.NATIVE else _EXACT_MAX_PAIRS


def _basis(d: np.ndarray) -> np.ndarray:
    """Rows: d and two unit vectors across it (a right-handed frame)."""
    # plain floats: numpy's cross/norm/stack on 3-vectors cost ~0.1-0.3 ms a frame in overhead
    x, y, z = (float(v) for v in np.asarray(d, dtype=np.float64).reshape(3))
    n = math.sqrt(x * x + y * y + z * z)
    if not math.isfinite(n) or n < 1e-9:
        raise ValueError(f"sightline direction {[x, y, z]} is not a finite non-zero vector")
    x, y, z = x / n, y / n, z / n
    if abs(z) < 0.9:  # e1 = d x (0, 0, 1)
        a1, a2, a3 = y, -x, 0.0
    else:  # e1 = d x (1, 0, 0)
        a1, a2, a3 = 0.0, z, -y
    m = math.sqrt(a1 * a1 + a2 * a2 + a3 * a3)
    a1, a2, a3 = a1 / m, a2 / m, a3 / m
    # e2 = d x e1
    return np.array([[x, y, z], [a1, a2, a3], [y * a3 - z * a2, z * a1 - x * a3, x * a2 - y * a1]])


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


def occluded_exact(points_mm: np.ndarray, eye_mm: np.ndarray, direction: np.ndarray, *,
                   theta_deg: float, gap_mm: float = 0.0, labels: np.ndarray | None = None,
                   max_pairs: int | None = None) -> np.ndarray | None:
    """The reference's decision on candidate pairs only (bool (N,) hidden; see the module doc).

    Returns None, without deciding, when more than ``max_pairs`` candidate pairs would be needed
    (dense sets with a long reach: the buffer of :func:`occluded_fast` is cheaper there).
    """
    pts = np.asarray(points_mm).reshape(-1, 3)
    lab = _check_labels(labels, pts.shape[0])
    # float32 coordinates in float64 arithmetic, as the reference: the same rounding, the same answer
    c = sightline_coords(pts, eye_mm, direction).astype(np.float64)
    return _exact_from_coords(c, theta_deg=theta_deg, gap_mm=gap_mm, labels=lab, max_pairs=max_pairs)


def _exact_from_coords(c: np.ndarray, *, theta_deg: float, gap_mm: float, labels: np.ndarray | None,
                       max_pairs: int | None) -> np.ndarray | None:
    """:func:`occluded_exact` on (N, 3) float64 sightline coordinates (a, w1, w2).

    In depth slabs (points sorted by a): a slab's points can only be hidden by the points before
    its end, whose cones reach at most tan(theta) (slab's max a - min a - gap) across d, so the
    near slabs use small cells and few pairs (~2.5x fewer pairs than one global cell size)."""
    n = c.shape[0]
    hidden = np.zeros(n, dtype=bool)
    if n < 2:
        return hidden
    if not np.isfinite(c.sum()):
        raise ValueError("occlusion points must be finite (take the visible set S first)")
    order = np.argsort(c[:, 0], kind="stable")
    a, w1, w2 = (np.ascontiguousarray(c[order, k]) for k in range(3))
    lab = None if labels is None else labels[order]
    tan_t = math.tan(math.radians(theta_deg))
    lo1, lo2 = float(w1.min()), float(w2.min())
    area = max(float(w1.max()) - lo1, 1e-6) * max(float(w2.max()) - lo2, 1e-6)
    n_slabs = 1 if n < 400 else 4
    plans = []
    total = 0
    for j in range(n_slabs):
        i0, i1 = j * n // n_slabs, (j + 1) * n // n_slabs
        reach = tan_t * (float(a[i1 - 1] - a[0]) - gap_mm)
        if not reach > 0:  # nothing this near is far enough behind anything else
            continue
        # a cell >= the reach keeps every occluding pair in neighbouring cells; >= area / 4N caps the table
        side = max(reach * (1 + 1e-9) + 1e-9, math.sqrt(area / (4 * i1)))
        cx = ((w1[:i1] - lo1) / side).astype(np.int64) + 1  # one empty cell of margin on each side
        cy = ((w2[:i1] - lo2) / side).astype(np.int64) + 1
        ny = int(cy.max()) + 2
        key = cx * ny + cy
        per = np.bincount(key, minlength=(int(cx.max()) + 2) * ny)
        nk = key[None, i0:] + np.array([dx * ny + dy for dx in (-1, 0, 1) for dy in (-1, 0, 1)])[:, None]
        cnt = per[nk].reshape(-1)  # candidates of every slab point in each of the 9 cells around it
        total += int(cnt.sum())
        plans.append((i0, i1, key, per, nk, cnt, ny))
    if max_pairs is not None and total > max_pairs:
        return None
    native = np.zeros(n, dtype=bool) if envelope.NATIVE else None
    for i0, i1, key, per, nk, cnt, ny in plans:
        cell_order = np.argsort(key, kind="stable")
        first = np.cumsum(per) - per
        if native is not None:  # the same pair test in C, without the arrays of every pair (_kernels.c)
            envelope._kernels.exact_hits(a, w1, w2, lab, key, cell_order, first, per, ny, i0, i1, tan_t,
                                         float(gap_mm), native)
            continue
        m = int(cnt.sum())
        q = np.repeat(np.tile(np.arange(i0, i1), 9), cnt)
        cum = np.cumsum(cnt) - cnt
        s = cell_order[np.repeat(first[nk].reshape(-1) - cum, cnt) + np.arange(m)]
        da = a[q] - a[s] - gap_mm
        dw2 = (w1[q] - w1[s]) ** 2 + (w2[q] - w2[s]) ** 2
        hit = (da > 0) & (dw2 < (tan_t * da) ** 2)
        if lab is not None:
            lq = lab[q]
            hit &= (lq < 0) | (lq != lab[s])
        hidden[order[q[hit]]] = True
    if native is not None:
        hidden[order[native]] = True
    return hidden


def occluded_fast(points_mm: np.ndarray, eye_mm: np.ndarray, direction: np.ndarray, *,
                  theta_deg: float, cell_mm: float | None = None, gap_mm: float = 0.0,
                  labels: np.ndarray | None = None, exact_max_pairs: int | None = None) -> np.ndarray:
    """Fast occlusion: :func:`occluded_exact` up to ``exact_max_pairs`` candidate pairs (0: never;
    None: :func:`exact_max_pairs_limit`), else the cone envelope buffer of occlusion_buffer.py (bool (N,) hidden).

    Same meaning as :func:`occluded_reference` (``gap_mm``, ``labels``). The buffer's cells are
    ``cell_mm`` wide (default 1 mm up to 50k points, where the cells dominate the cost anyway and
    sparse cones need them: agreement 99.3-99.7 % instead of 98.7-99.4 % at 1.5 mm; 1.5 mm above),
    coarser only when the cloud spans more than occlusion_buffer.MAX_CELLS - 2 cells across d.
    Per-point passes run in the C kernels of _kernels.c, or without them through OpenCV
    (cv2.transform for the coordinates, cv2.remap for the bilinear read, which quantises the
    weights to 1/32 cell: ~0.3 mm along d) and numpy in 16k-point chunks, on per-thread
    workspace arrays (see occlusion_buffer.py).
    """
    pts = np.asarray(points_mm).reshape(-1, 3)
    n = pts.shape[0]
    if n == 0:
        return np.zeros(0, dtype=bool)
    lab = _check_labels(labels, n)
    if exact_max_pairs is None:
        exact_max_pairs = exact_max_pairs_limit()
    if n <= _EXACT_MAX_POINTS and exact_max_pairs > 0:
        exact = occluded_exact(pts, eye_mm, direction, theta_deg=theta_deg, gap_mm=gap_mm, labels=lab,
                               max_pairs=exact_max_pairs)
        if exact is not None:
            return exact
    if cell_mm is None:
        cell_mm = 1.0 if n <= 50_000 else 1.5
    B = _basis(direction)
    off = B @ np.asarray(eye_mm, dtype=np.float64).reshape(3)
    return occluded_buffer(pts, B, off, tan_t=math.tan(math.radians(theta_deg)), cell_mm=cell_mm,
                           gap_mm=gap_mm, labels=lab)


def gaussian_weights(points_mm: np.ndarray, eye_mm: np.ndarray, direction: np.ndarray, *,
                     sigma_deg: float) -> np.ndarray:
    """Weights in [0, 1] by the angle between (q - p) and d: exp(-angle^2 / (2 sigma^2))."""
    c = sightline_coords(points_mm, eye_mm, direction)
    return _gauss(np.sqrt(c[:, 1] ** 2 + c[:, 2] ** 2), c[:, 0], sigma_deg)


def _gauss(lat: np.ndarray, a: np.ndarray, sigma_deg: float) -> np.ndarray:
    ang = np.degrees(np.arctan2(lat, a))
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
    lab = _check_labels(labels, pts.shape[0]) if occlusion else None
    # one coordinate pass for the cone, the occlusion and the weights (per point the same values
    # as visible_mask, occluded_exact and gaussian_weights compute on their own)
    c = sightline_coords(pts, eye_mm, direction)
    a = c[:, 0]
    lat = np.sqrt(c[:, 1] ** 2 + c[:, 2] ** 2)
    with np.errstate(invalid="ignore"):
        vis = (a > 0) & (np.maximum(lat - radius_mm, 0.0) < math.tan(math.radians(epsilon_deg)) * a)
    idx = np.flatnonzero(vis)
    if idx.size == 0:
        return out
    keep = np.ones(idx.size, dtype=bool)
    if occlusion:
        sub_lab = None if lab is None else lab[idx]
        hidden = None
        if idx.size <= _EXACT_MAX_POINTS:
            hidden = _exact_from_coords(c[idx].astype(np.float64), theta_deg=theta_deg, gap_mm=gap_mm,
                                        labels=sub_lab, max_pairs=exact_max_pairs_limit())
        if hidden is None:
            hidden = occluded_fast(pts[idx], eye_mm, direction, theta_deg=theta_deg, gap_mm=gap_mm,
                                   labels=sub_lab, exact_max_pairs=0)
        keep = ~hidden
    sel = idx[keep]
    out[sel] = _gauss(lat[sel], a[sel], sigma_deg)
    return out
