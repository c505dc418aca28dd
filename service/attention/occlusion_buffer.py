"""The envelope-buffer occlusion test of ``visibility.occluded_fast`` (see envelope.py for the grid).

Per point, in float32 through OpenCV and numpy with workspace arrays (no per-call allocations):
the sightline coordinates (cv2.transform, one matrix row per coordinate: planar output, no
de-interleaving), cell coordinates, the depth in uint16 codes, the splat and envelope, then a
bilinear read back (cv2.remap) and the comparison F(w(q)) < a(q) - gap.

Labels (one int per point, -1 = none) keep an object from shadowing itself: per cell, the
envelope of the unlabelled points and the best two from different labels, so a point reads the
best envelope of everything but its own object.
"""

from __future__ import annotations

import logging
import math
from collections.abc import Callable

import cv2
import numpy as np

from gazetable.service.attention.envelope import (BORDER, CHUNK, Workspace, code_unit, cone_envelope,
                                                  finish_envelope, grid_side, pyramid_levels, splat, splat_buffer,
                                                  workspace)

logger = logging.getLogger(__name__)

MAX_CELLS = 768  # per side of the buffer: bounds memory and time for wide cones
MAX_REACH_CELLS = 256  # bounds the pyramid; beyond it the cell grows
_ROW = 1024  # points per row of the remap maps (remap takes < 32767 per side)
_EPS_CODES = 2.0  # codes: truncation (< 1) plus remap's rounding (<= 0.5) of a point's own cone


def occluded_buffer(points_mm: np.ndarray, basis: np.ndarray, eye_offset: np.ndarray, *, tan_t: float,
                    cell_mm: float, gap_mm: float, labels: np.ndarray | None) -> np.ndarray:
    """Hidden (bool (N,)) through the envelope buffer: ``basis`` rows d, e1, e2; ``eye_offset`` =
    basis @ eye. Cells ``cell_mm`` wide, coarser when the cloud spans more than MAX_CELLS - 2."""
    pts = np.asarray(points_mm).reshape(-1, 3)
    n = pts.shape[0]
    if n == 0:
        return np.zeros(0, dtype=bool)
    if not np.issubdtype(pts.dtype, np.number):
        raise ValueError(f"occlusion points must be numbers, got {pts.dtype}")
    ws = workspace()
    M = np.c_[np.asarray(basis, dtype=np.float64), -np.asarray(eye_offset, dtype=np.float64).reshape(3)]
    a, y, x = _sightline_columns(pts, M, ws)
    a_lo, a_hi, y_lo, y_hi, x_lo, x_hi = (float(v) for v in (a.min(), a.max(), y.min(), y.max(), x.min(), x.max()))
    if not math.isfinite(a_lo + a_hi + y_lo + y_hi + x_lo + x_hi):  # NaN and inf reach the extremes
        raise ValueError("occlusion points must be finite (take the visible set S first)")
    h = max(cell_mm, max(y_hi - y_lo, x_hi - x_lo) / (MAX_CELLS - 2), tan_t * (a_hi - a_lo) / MAX_REACH_CELLS, 1e-3)
    step_mm = h / tan_t  # a-mm per cell across

    def reach(a_min: float) -> int:
        return int(math.ceil(tan_t * (a_hi - a_min) / h)) + 1

    levels = pyramid_levels(reach(a_lo))
    # the largest cell coordinate, computed as the per-point pass below computes it (float32)
    shape = tuple(grid_side(float(np.float32(hi) * np.float32(1.0 / h) + np.float32(BORDER - lo / h)), levels)
                  for lo, hi in ((y_lo, y_hi), (x_lo, x_hi)))
    unit, far = code_unit(a_hi - a_lo, step_mm, levels)
    step_code = step_mm / unit
    # per chunk: cell coordinates (>= BORDER) and depth codes in place, then the splat of the chunk
    scale = (np.float32(1.0 / h), np.float32(BORDER - y_lo / h), np.float32(BORDER - x_lo / h),
             np.float32(1.0 / unit), np.float32(-a_lo / unit))
    unlabelled = labels is None or not bool(np.any(labels >= 0))
    buf = splat_buffer(shape, ws, "all") if unlabelled else None
    for i in range(0, n, CHUNK):
        j = min(i + CHUNK, n)
        yc, xc, ac = y[i:j], x[i:j], a[i:j]
        yc *= scale[0]
        yc += scale[1]
        xc *= scale[0]
        xc += scale[2]
        ac *= scale[3]
        ac += scale[4]  # a is now the depth code (a - a_lo) / unit
        if buf is not None:
            splat(buf, shape[1], yc, xc, ac, step_code=step_code, ws=ws)
    thr_code = np.float32(gap_mm / unit + _EPS_CODES)
    if buf is not None:
        F = finish_envelope(buf, shape, step_code=step_code, reach_cells=reach(a_lo), far_code=far, ws=ws, tag="all")
        return _read_compare(F, x, y, a, thr_code, ws)
    env = _labelled_envelope(y, x, a, labels, shape=shape, step_code=step_code, far=far, ws=ws,
                             reach=lambda c: reach(a_lo + c * unit))
    return env < a - thr_code


def _sightline_columns(pts: np.ndarray, M: np.ndarray, ws: Workspace) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """a, y (e1), x (e2) as float32 workspace columns: one cv2.transform per matrix row, so the
    output is planar (de-interleaving (N, 3) costs more than the transform), in chunks."""
    n = pts.shape[0]
    P = ws.get("P", (CHUNK, 1, 3), np.float32)
    cols3 = [ws.get(name, (n, 1), np.float32) for name in ("a", "y", "x")]
    for i in range(0, n, CHUNK):
        j = min(i + CHUNK, n)
        Pc = P[:j - i]
        np.copyto(Pc.reshape(j - i, 3), pts[i:j], casting="unsafe")
        for row, dst in enumerate(cols3):
            cv2.transform(Pc, M[row:row + 1], dst=dst[i:j])
    return cols3[0].reshape(-1), cols3[1].reshape(-1), cols3[2].reshape(-1)


def _read_compare(F: np.ndarray, x: np.ndarray, y: np.ndarray, a_code: np.ndarray, thr_code: np.float32,
                  ws: Workspace) -> np.ndarray:
    """Hidden where the bilinear read of F (cv2.remap on rows of _ROW points) < a_code - thr_code."""
    n = x.shape[0]
    out = np.empty(n, dtype=bool)
    env = ws.get("env", CHUNK, F.dtype)
    thr = ws.get("thr", CHUNK, np.float32)
    for i in range(0, n, CHUNK):  # CHUNK is a multiple of _ROW
        j = min(i + CHUNK, n)
        m = (j - i) // _ROW * _ROW
        e = env[:j - i]
        if m:
            cv2.remap(F, x[i:i + m].reshape(-1, _ROW), y[i:i + m].reshape(-1, _ROW), cv2.INTER_LINEAR,
                      dst=e[:m].reshape(-1, _ROW), borderMode=cv2.BORDER_REPLICATE)
        if j - i > m:
            e[m:] = cv2.remap(F, x[i + m:j].reshape(1, -1), y[i + m:j].reshape(1, -1), cv2.INTER_LINEAR,
                              borderMode=cv2.BORDER_REPLICATE).reshape(-1)
        t = thr[:j - i]
        np.subtract(a_code[i:j], thr_code, out=t)
        np.less(e, t, out=out[i:j])
    return out


def _labelled_envelope(y: np.ndarray, x: np.ndarray, a_code: np.ndarray, lab: np.ndarray, *,
                       shape: tuple[int, int], step_code: float, far: int, ws: Workspace,
                       reach: Callable[[float], int]) -> np.ndarray:
    """Per point: the envelope (float32 codes) of all cones except those of its own label."""
    rows, cols = shape
    free = lab < 0
    if np.any(free):
        F_free = cone_envelope(y[free], x[free], a_code[free], shape=shape, step_code=step_code,
                               reach_cells=reach(float(a_code[free].min())), far_code=far, ws=ws, tag="free")
    else:
        F_free = np.full(shape, far, np.uint16)
    m1 = np.full(shape, far, np.uint16)  # best labelled envelope, its label, best of the other labels
    l1 = np.full(shape, -1, np.int64)
    m2 = np.full(shape, far, np.uint16)
    iy, ix = np.floor(y).astype(np.intp), np.floor(x).astype(np.intp)
    order = np.argsort(lab, kind="stable")
    uniq, starts = np.unique(lab[order], return_index=True)
    bounds = np.r_[starts, lab.size]
    for k, L in enumerate(uniq):
        if L < 0:
            continue
        sel = order[bounds[k]:bounds[k + 1]]
        r = reach(float(a_code[sel].min()))
        levels = pyramid_levels(r)
        r0, c0 = max(int(iy[sel].min()) - r - BORDER, 0), max(int(ix[sel].min()) - r - BORDER, 0)
        yw, xw = y[sel] - np.float32(r0), x[sel] - np.float32(c0)
        wshape = (grid_side(float(yw.max()) + r, levels), grid_side(float(xw.max()) + r, levels))
        FL = cone_envelope(yw, xw, a_code[sel], shape=wshape, step_code=step_code, reach_cells=r, far_code=far,
                           ws=ws, tag="lab")
        hr, hc = min(wshape[0], rows - r0), min(wshape[1], cols - c0)
        FL = FL[:hr, :hc]
        v1, vl, v2 = m1[r0:r0 + hr, c0:c0 + hc], l1[r0:r0 + hr, c0:c0 + hc], m2[r0:r0 + hr, c0:c0 + hc]
        better = FL < v1
        np.copyto(v2, np.where(better, v1, np.minimum(v2, FL)))
        np.copyto(v1, np.where(better, FL, v1))
        np.copyto(vl, np.where(better, L, vl))
    G = np.minimum(F_free, m1).reshape(-1)  # for points of another label than l1
    H = np.minimum(F_free, m2).reshape(-1)  # for points of label l1
    l1f = l1.reshape(-1)
    base = iy * cols + ix
    fy, fx = y - iy.astype(np.float32), x - ix.astype(np.float32)
    corner = [np.where(l1f[b] == lab, H[b], G[b]).astype(np.float32)
              for b in (base, base + 1, base + cols, base + cols + 1)]
    return (1 - fy) * ((1 - fx) * corner[0] + fx * corner[1]) + fy * ((1 - fx) * corner[2] + fx * corner[3])
