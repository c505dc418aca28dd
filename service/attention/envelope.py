"""Lower envelope of occluder cones on an orthographic grid across the sightline (for visibility.py).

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

import cv2
import numpy as np

logger = logging.getLogger(__name__)

FAR = np.float32(1e9)  # "no occluder" in a buffer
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


def _cone_upsample(C: np.ndarray, k: int, step: float, shape: tuple[int, int]) -> np.ndarray:
    """Fine cells from coarse centres (coarse j at fine j*k): min over the 4 around of C_j + dist."""
    R, Q = C.shape
    t = np.arange(k, dtype=np.float32)
    out = np.full(((R - 1) * k, (Q - 1) * k), FAR, np.float32)
    for di in (0, 1):
        for dj in (0, 1):
            dist = np.sqrt((t[:, None] - di * k) ** 2 + (t[None, :] - dj * k) ** 2) * np.float32(step)
            blk = C[di:R - 1 + di, dj:Q - 1 + dj][:, None, :, None] + dist[None, :, None, :]
            np.minimum(out, blk.reshape(out.shape), out=out)
    res = np.full(shape, FAR, np.float32)
    r, q = min(shape[0], out.shape[0]), min(shape[1], out.shape[1])
    res[:r, :q] = out[:r, :q]
    return res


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
    pr = -(-rows // k) * k + 1 if reach_cells > k else rows  # coarse centres on fine ones, both ends
    pc = -(-cols // k) * k + 1 if reach_cells > k else cols
    buf = np.full(pr * pc, FAR, np.float32)
    if pc != cols:
        idx = idx + (idx // cols) * (pc - cols)
    s = np.float32(step)
    f1s, f2s, g1s, g2s = f1 * f1, f2 * f2, (1 - f1) ** 2, (1 - f2) ** 2
    for sq1, sq2, off in ((f1s, f2s, 0), (f1s, g2s, 1), (g1s, f2s, pc), (g1s, g2s, pc + 1)):
        val = np.sqrt(sq1 + sq2)
        val *= s
        val += a
        np.minimum.at(buf, idx + off if off else idx, val)
    F = buf.reshape(pr, pc)
    _chamfer(F, step, min(k, reach_cells))
    if reach_cells > k:
        C = np.ascontiguousarray(F[::k, ::k])
        _chamfer(C, step * k, -(-reach_cells // k) + 1)
        np.minimum(F, _cone_upsample(C, k, step, F.shape), out=F)
    return F[:rows, :cols]
