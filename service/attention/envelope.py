"""Lower envelope of occluder cones on an orthographic grid across the sightline (for visibility.py).

:func:`occluded_buffer` is the whole buffer test of ``visibility.occluded_fast``: coordinates in
chunks that stay in cache (cv2.transform, then planar float32 columns), the splat below, the
envelope, a bilinear read back (cv2.remap with separate x and y maps) and the comparison.

For occluders s with depth a(s) along d and offset w(s) across it, the envelope is
F(c) = min_s a(s) + |c - w(s)| / tan(theta); a point q is hidden when F(w(q)) < a(q).
Built in two levels so the cost does not grow with the cone's reach in cells:
- fine: exact cone values at the 4 cell centres around each point (np.minimum.at), then a few
  5x5 chamfer min-plus passes (cv2.erode with flat ring kernels + a constant per ring);
- coarse (every k-th fine centre): sampled from the fine buffer, chamfer-propagated over the whole
  reach at 1/k^2 of the cells, brought back by a cone upper bound min_j C_j + |c - c_j| / tan
  (never below the true envelope, unlike bilinear interpolation, which cuts the ridges between
  cones and hides points that are visible).
Every buffer value is a path length >= the straight distance, so errors are misses near cone
edges, second order in the cell size.
"""

from __future__ import annotations

import logging
import math
from collections.abc import Callable

import cv2
import numpy as np

logger = logging.getLogger(__name__)

FAR = np.float32(1e9)  # "no occluder" in a buffer
MAX_CELLS = 768  # per side of the buffer: bounds memory and time for wide cones
MAX_REACH_CELLS = 256  # bounds the coarse chamfer passes; beyond it the cell grows
_ROW = 1024  # points per row of the remap maps (remap takes < 32767 per side)
FINE_ITERS = 4  # fine 5x5 chamfer passes (2 cells each) before the coarse level takes over
_CHUNK = 16384  # points per coordinate chunk: its (n, 3) float64 transform output stays in L2
_CROSS = cv2.getStructuringElement(cv2.MORPH_CROSS, (3, 3))
_SQUARE = np.ones((3, 3), np.uint8)
# knight moves make it a 5x5 chamfer: within ~2 % of Euclidean instead of 8 % (octagonal)
_KNIGHT = np.array([[0, 1, 0, 1, 0], [1, 0, 0, 0, 1], [0, 0, 0, 0, 0], [1, 0, 0, 0, 1], [0, 1, 0, 1, 0]], np.uint8)


def _chamfer(F: np.ndarray, step: float, iters: int) -> None:
    """In place: ``iters`` 5x5 chamfer min-plus passes with an axis step of ``step`` (a-units)."""
    e = np.empty_like(F)
    costs = ((_KNIGHT, np.float32(step * math.sqrt(5.0))), (_SQUARE, np.float32(step * math.sqrt(2.0))),
             (_CROSS, np.float32(step)))
    for it in range(iters):
        prev = F.copy() if it % 8 == 7 else None
        for kernel, cost in costs:
            # numpy for the add: cv2.add with a scalar costs ~1 ms per call here
            cv2.erode(F, kernel, dst=e, borderType=cv2.BORDER_CONSTANT, borderValue=float(FAR))
            e += cost
            np.minimum(F, e, out=F)
        if prev is not None and np.array_equal(prev, F):  # converged early (short depth range)
            return


def _min_cone_upsample(F: np.ndarray, C: np.ndarray, k: int, step: float) -> None:
    """In place: F = min(F, min over the 4 coarse centres around of C_j + dist) (coarse j at fine
    j*k). Written into two preallocated blocks: no full-size temporaries per corner."""
    R, Q = C.shape
    r, q = min(F.shape[0], (R - 1) * k), min(F.shape[1], (Q - 1) * k)
    t = np.arange(k, dtype=np.float32)
    up = np.empty((R - 1, k, Q - 1, k), np.float32)
    tmp = np.empty_like(up)
    for n_corner, (di, dj) in enumerate(((0, 0), (0, 1), (1, 0), (1, 1))):
        dist = np.sqrt((t[:, None] - di * k) ** 2 + (t[None, :] - dj * k) ** 2) * np.float32(step)
        dst = up if n_corner == 0 else tmp
        np.add(C[di:R - 1 + di, dj:Q - 1 + dj][:, None, :, None], dist[None, :, None, :], out=dst)
        if n_corner:
            np.minimum(up, tmp, out=up)
    fine = up.reshape((R - 1) * k, (Q - 1) * k)
    np.minimum(F[:r, :q], fine[:r, :q], out=F[:r, :q])


def cone_envelope(idx: np.ndarray, f1: np.ndarray, f2: np.ndarray, a: np.ndarray, *, shape: tuple[int, int],
                  step: float, reach_cells: int, k: int = 4) -> np.ndarray:
    """Envelope buffer of ``shape`` (float32) from points in flat cells ``idx`` (row-major in ``shape``).

    ``idx`` is the cell at or below-left of each point, (f1, f2) its fractions in [0, 1) along rows
    and columns (float32); ``idx`` + 1 and + cols + 1 must be inside. ``step`` = cell size /
    tan(theta); ``reach_cells`` = how far a cone must spread (in cells). Each point writes its
    exact cone value at the 4 centres around it, so its own cone, read back bilinearly, stays >=
    its own a (cones are convex): no self-occlusion from the grid.
    """
    rows, cols = shape
    pr, pc = _padded(rows, cols, reach_cells, k)
    buf = np.full(pr * pc, FAR, np.float32)
    idx = idx.astype(np.intp, copy=False)  # ufunc.at's fast path wants intp indices
    if pc != cols:
        idx = idx + (idx // cols) * (pc - cols)
    _splat(buf, pc, idx, f1, f2, a, step)
    return _propagate(buf, (pr, pc), shape, step, reach_cells, k)


def cone_envelope_xy(x: np.ndarray, y: np.ndarray, a: np.ndarray, *, shape: tuple[int, int], step: float,
                     reach_cells: int, k: int = 4) -> np.ndarray:
    """:func:`cone_envelope` from continuous cell coordinates (x along columns, y along rows, >= 0;
    float32), in chunks whose temporaries stay in cache (at 200k points the per-point passes,
    not the arithmetic, were the cost)."""
    rows, cols = shape
    pr, pc = _padded(rows, cols, reach_cells, k)
    buf = np.full(pr * pc, FAR, np.float32)
    for i in range(0, a.size, _CHUNK):
        xs, ys = x[i:i + _CHUNK], y[i:i + _CHUNK]
        ix, iy = xs.astype(np.intp), ys.astype(np.intp)  # floor: the coordinates are >= 0
        idx = iy * pc
        idx += ix
        _splat(buf, pc, idx, ys - iy.astype(np.float32), xs - ix.astype(np.float32), a[i:i + _CHUNK], step)
    return _propagate(buf, (pr, pc), shape, step, reach_cells, k)


def _padded(rows: int, cols: int, reach_cells: int, k: int) -> tuple[int, int]:
    """Buffer shape with coarse centres on fine ones at both ends (when the coarse level runs)."""
    if reach_cells <= k:
        return rows, cols
    return -(-rows // k) * k + 1, -(-cols // k) * k + 1


def _splat(buf: np.ndarray, pc: int, idx: np.ndarray, f1: np.ndarray, f2: np.ndarray, a: np.ndarray,
           step: float) -> None:
    """Exact cone values at the 4 cell centres around each point, min-scattered into ``buf``."""
    s = np.float32(step)
    # the distances to the 4 centres in a-units, scaled once; cv2.magnitude is one pass per corner
    d1, d2 = f1 * s, f2 * s
    e1, e2 = s - d1, s - d2
    for x1, x2, off in ((d1, d2, 0), (d1, e2, 1), (e1, d2, pc), (e1, e2, pc + 1)):
        val = cv2.magnitude(x1, x2).reshape(-1)
        val += a
        np.minimum.at(buf[off:], idx, val)  # a view per corner instead of idx + off


def _propagate(buf: np.ndarray, padded: tuple[int, int], shape: tuple[int, int], step: float, reach_cells: int,
               k: int) -> np.ndarray:
    """Fine chamfer over k cells, coarse chamfer over the reach, brought back by cone upper bounds."""
    pr, pc = padded
    rows, cols = shape
    F = buf.reshape(pr, pc)
    _chamfer(F, step, min(FINE_ITERS, reach_cells))
    if reach_cells > k:
        C = np.ascontiguousarray(F[::k, ::k])
        _chamfer(C, step * k, -(-reach_cells // k) + 1)
        _min_cone_upsample(F, C, k, step)
    return F[:rows, :cols]


def occluded_buffer(points_mm: np.ndarray, basis: np.ndarray, eye_offset: np.ndarray, *, tan_t: float,
                    cell_mm: float, gap_mm: float, labels: np.ndarray | None) -> np.ndarray:
    """Hidden (bool (N,)) through the envelope buffer: ``basis`` rows d, e1, e2; ``eye_offset`` =
    basis @ eye. Cells ``cell_mm`` wide, coarser when the cloud spans more than MAX_CELLS - 2."""
    pts = np.asarray(points_mm).reshape(-1, 1, 3)
    if pts.dtype not in (np.float32, np.float64):
        pts = pts.astype(np.float64)
    n = pts.shape[0]
    npad = -(-n // _ROW) * _ROW  # whole remap rows, padded with copies of point 0
    a, y, x = (np.empty(npad, np.float32) for _ in range(3))  # along d; rows (e1), columns (e2)
    M = np.c_[basis, -np.asarray(eye_offset, dtype=np.float64)]
    for i in range(0, n, _CHUNK):
        j = min(i + _CHUNK, n)
        c = cv2.transform(pts[i:j], M)
        a[i:j], y[i:j], x[i:j] = c[:, 0, 0], c[:, 0, 1], c[:, 0, 2]
    for col in (a, y, x):
        col[n:] = col[0]
    a_lo, a_hi, y_lo, y_hi, x_lo, x_hi = (float(v) for v in (a.min(), a.max(), y.min(), y.max(), x.min(), x.max()))
    if not math.isfinite(a_lo + a_hi + y_lo + y_hi + x_lo + x_hi):  # NaN and inf reach the extremes
        raise ValueError("occlusion points must be finite (take the visible set S first)")
    h = max(cell_mm, max(y_hi - y_lo, x_hi - x_lo) / (MAX_CELLS - 2), tan_t * (a_hi - a_lo) / MAX_REACH_CELLS, 1e-3)
    for col, lo in ((y, y_lo), (x, x_lo)):  # continuous cell coordinates, one cell of margin: >= 1
        m = col.reshape(-1, _ROW)  # image-shaped: OpenCV runs row by row, (N, 1) costs per point
        cv2.addWeighted(m, 1.0 / h, m, 0.0, 1.0 - lo / h, dst=m)  # one pass for (w - lo) / h + 1
    rows, cols = int(y[:n].max()) + 3, int(x[:n].max()) + 3
    an = a[:n]
    step = h / tan_t

    def reach(a_min: float) -> int:
        return int(math.ceil(tan_t * (a_hi - a_min) / h)) + 1

    if labels is None or bool(np.all(labels < 0)):
        F = cone_envelope_xy(x[:n], y[:n], an, shape=(rows, cols), step=step, reach_cells=reach(a_lo))
        env = cv2.remap(F, x.reshape(-1, _ROW), y.reshape(-1, _ROW), cv2.INTER_LINEAR,
                        borderMode=cv2.BORDER_CONSTANT, borderValue=float(FAR)).reshape(-1)[:n]
    else:
        iy, ix = y[:n].astype(np.intp), x[:n].astype(np.intp)  # floor, as the coordinates are >= 1
        fy, fx = y[:n] - iy.astype(np.float32), x[:n] - ix.astype(np.float32)
        env = _labelled_envelope(iy * cols + ix, fy, fx, an, labels, rows, cols, step, reach)
    return env < an - np.float32(gap_mm) - np.float32(1e-3 / tan_t)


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
