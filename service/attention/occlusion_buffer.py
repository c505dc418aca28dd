"""The envelope-buffer occlusion test of ``visibility.occluded_fast`` (see envelope.py for the grid).

Per point, in float32 with workspace arrays (no per-call allocations): the sightline coordinates,
cell coordinates, the depth in uint16 codes, the splat and envelope, then a bilinear read back
and the comparison F(w(q)) < a(q) - gap. With the C kernels (``_kernels.c``, envelope.NATIVE,
built by the install) the coordinates, the scaling with the splat, and the read are one pass
each; without them numpy and OpenCV passes (cv2.transform, one matrix row per coordinate:
planar output; cv2.remap for the read), ~2x the time (bench/occlusion_scaling.py).

With the kernels the unlabelled test adds an exact check: the splat keeps each cell's nearest
point (its apex record), and a point the bilinear read leaves visible is tested exactly against
its cell's record. The bilinear read of a cone overestimates it by up to 0.71 cell x step near
the apex, so a point straight behind a near neighbour (on a voxel lattice, lines of points along
the sightline) was missed.

Labels (one int per point, -1 = none) keep an object from shadowing itself: per cell, the
envelope of the unlabelled points and the best two from different labels, so a point reads the
best envelope of everything but its own object.
"""

from __future__ import annotations

import logging
import math
from collections.abc import Callable
from typing import NamedTuple

import cv2
import numpy as np

from gazetable.service.attention import envelope
from gazetable.service.attention.envelope import (BORDER, CHUNK, Workspace, code_unit, cone_envelope,
                                                  finish_codes, finish_envelope, grid_side, pyramid_levels, splat,
                                                  splat_buffer, workspace)

logger = logging.getLogger(__name__)

MAX_CELLS = 768  # per side of the buffer: bounds memory and time for wide cones
MAX_REACH_CELLS = 256  # bounds the pyramid; beyond it the cell grows
APEX_CHECK = True  # the exact apex-record test (with the C kernels); benchmarks switch it off to compare
_ROW = 1024  # points per row of the remap maps (remap takes < 32767 per side)
_EPS_CODES = 2.0  # codes: truncation (< 1) plus remap's rounding (<= 0.5) of a point's own cone
_APEX_EPS_CODES = 0.5  # codes (~0.01 mm): float32 rounding in the apex test (it rounds the record conservatively)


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
    if envelope.NATIVE:  # one pass: the columns and their extremes
        a, y, x = (ws.get(name, n, np.float32) for name in ("a", "y", "x"))
        ext = envelope._kernels.project(np.ascontiguousarray(pts, dtype=np.float64), *M.reshape(-1).tolist(), a, y, x)
    else:
        a, y, x = _sightline_columns(pts, M, ws)
        ext = tuple(float(f(v)) for v in (a, y, x) for f in (np.min, np.max))
    a_lo, a_hi, y_lo, y_hi, x_lo, x_hi = ext
    if not math.isfinite(sum(ext)):  # NaN and inf reach the extremes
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
    g = _Grid(shape, step_mm / unit, far, reach(a_lo), float(gap_mm / unit))
    # cell coordinates (>= BORDER) and depth codes (a - a_lo) / unit, in place
    scale = (np.float32(1.0 / h), np.float32(BORDER - y_lo / h), np.float32(1.0 / h), np.float32(BORDER - x_lo / h),
             np.float32(1.0 / unit), np.float32(-a_lo / unit))
    unlabelled = labels is None or not bool(np.any(labels >= 0))
    if envelope.NATIVE:
        hidden = _native(y, x, a, scale, g, ws, splat_too=unlabelled)
    else:
        hidden = _numpy(y, x, a, scale, g, ws, splat_too=unlabelled)
    if hidden is not None:
        return hidden
    env = _labelled_envelope(y, x, a, labels, shape=shape, step_code=g.step_code, far=far, ws=ws,
                             reach=lambda c: reach(a_lo + c * unit))
    return env < a - np.float32(g.gap_code + _EPS_CODES)


class _Grid(NamedTuple):
    shape: tuple[int, int]
    step_code: float  # codes per cell across
    far: int  # the "no occluder" code
    reach: int  # cells
    gap_code: float


def _native(y: np.ndarray, x: np.ndarray, a: np.ndarray, scale: tuple[np.float32, ...], g: _Grid, ws: Workspace, *,
            splat_too: bool) -> np.ndarray | None:
    """The C kernels: scaling and splat (straight into the code grid, with the apex records) in
    one pass, the chamfer pyramid, the bilinear read with the exact apex test. None when only
    scaled (the labelled path splats per label)."""
    F = rec = None
    if splat_too:
        F = ws.get("allF", g.shape, np.uint16)
        F.fill(g.far)
        if APEX_CHECK:
            rec = ws.get("rec", F.size, np.uint32)
            rec.fill(np.uint32(0xFFFFFFFF))  # no point yet (_kernels.c pack_apex)
    step = float(np.float32(g.step_code))
    envelope._kernels.scale_splat(F, g.shape[1], y, x, a, step, *(float(v) for v in scale), float(g.far), rec)
    if F is None:
        return None
    finish_codes(F, step_code=g.step_code, reach_cells=g.reach, far_code=g.far, ws=ws)
    out = np.empty(a.shape[0], dtype=bool)
    thr = float(np.float32(g.gap_code + _EPS_CODES))
    if rec is None:
        envelope._kernels.bilinear_less(F, g.shape[0], g.shape[1], x, y, a, thr, out)
    else:
        envelope._kernels.bilinear_less(F, g.shape[0], g.shape[1], x, y, a, thr, out, rec, step,
                                        g.gap_code + _APEX_EPS_CODES)
    return out


def _numpy(y: np.ndarray, x: np.ndarray, a: np.ndarray, scale: tuple[np.float32, ...], g: _Grid, ws: Workspace, *,
           splat_too: bool) -> np.ndarray | None:
    """Without the kernels: per chunk the scaling in place and the numpy splat, then the float
    buffer's envelope and cv2.remap's read. None when only scaled."""
    buf = splat_buffer(g.shape, ws, "all") if splat_too else None
    for i in range(0, a.shape[0], CHUNK):
        j = min(i + CHUNK, a.shape[0])
        for col, (mul, add) in zip((y[i:j], x[i:j], a[i:j]), (scale[0:2], scale[2:4], scale[4:6])):
            col *= mul
            col += add
        if buf is not None:
            splat(buf, g.shape[1], y[i:j], x[i:j], a[i:j], step_code=g.step_code, ws=ws)
    if buf is None:
        return None
    F = finish_envelope(buf, g.shape, step_code=g.step_code, reach_cells=g.reach, far_code=g.far, ws=ws, tag="all")
    return _read_compare(F, x, y, a, np.float32(g.gap_code + _EPS_CODES), ws)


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
    """Hidden where the bilinear read of F (cv2.remap on rows of _ROW points, weights in 1/32 cell;
    the C kernel's bilinear_less uses exact float32 weights) < a_code - thr_code."""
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
