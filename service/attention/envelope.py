"""Lower envelope of occluder cones on an orthographic grid across the sightline (for visibility.py).

For occluders s with depth a(s) along d and offset w(s) across it, the envelope is
F(c) = min_s a(s) + |c - w(s)| / tan(theta); a point q is hidden when F(w(q)) < a(q).
:func:`cone_envelope` builds it from points in continuous cell coordinates:
- splat: the exact cone value of each point at the 4 cell centres around it (np.minimum.at),
  so a point's own cone, read back bilinearly, never drops below its own a (cones are convex);
- quantised to uint16 (``unit`` a-mm per code, a few hundredths of a mm): a chamfer pass in
  numpy's uint16 min/add runs ~2.5x faster than with float32 cv2.erode (6x float32 numpy);
- a pyramid of 5x5 chamfer min-plus passes (flat, contiguous shifted slices): a few passes
  at the fine level, the long reach at levels of 1/k the cells, each level's centres written
  back into the finer one and spread by two more passes (5x5 steps of <= 2 cells are exact
  Euclidean distances). Costs are rounded up, so every value is a path length >= the straight
  distance: errors are misses near cone edges, never a point hidden by too short a path.
Arrays come from a per-thread :class:`Workspace`: the stage calls this every frame, and fresh
multi-megabyte temporaries cost ~1100-3500 page faults (0.7-2.3 ms of system time) a call at 200k points.
The splat and the chamfer passes run in the C kernels of ``_kernels.c`` when they are built
(``NATIVE``): the same arithmetic, bit for bit, without np.minimum.at's ~5 ns an element (4 calls
a point) and with one sweep a chamfer pass instead of ~12 numpy passes.
"""

from __future__ import annotations

import logging
import math
import threading

import numpy as np

try:
    from gazetable.service.attention import _kernels
except ImportError:  # a source tree whose extension is not built: the numpy passes below (slower)
    _kernels = None

logger = logging.getLogger(__name__)
NATIVE = _kernels is not None  # tests and benchmarks switch it off to run the numpy passes

FAR_CODE = 65535  # uint16 ceiling; the "no occluder" code sits below it by the largest step cost
BORDER = 2  # cells of "no occluder" around every grid: the 5x5 passes read 2 cells out
PYRAMID_K = 4  # cells per coarse cell and axis
TOP_REACH = 6  # a level whose reach is at most this many cells is chamfered to convergence
PASSES_BEFORE = 3  # fine passes before a level's centres are sampled (accuracy of the samples)
PASSES_AFTER = 2  # passes after the coarse centres come back (spreads them over <= 2 cells)
_SPLAT_FAR = np.float32(1e9)
CHUNK = 16384  # points per chunk of the per-point passes: a dozen float32 temporaries fit in L2


class Workspace:
    """Named arrays reused between calls (grown by 25 % when too small); one per thread."""

    def __init__(self) -> None:
        self._arrays: dict[str, np.ndarray] = {}

    def get(self, name: str, shape: int | tuple[int, ...], dtype: type | np.dtype) -> np.ndarray:
        dims = (shape,) if isinstance(shape, int) else tuple(shape)
        size = math.prod(dims)
        dt = np.dtype(dtype)
        arr = self._arrays.get(name)
        if arr is None or arr.dtype != dt or arr.size < size:
            arr = np.empty(max(size + size // 4, 16), dt)
            self._arrays[name] = arr
        return arr[:size].reshape(dims)


_local = threading.local()


def workspace() -> Workspace:
    """This thread's workspace (a shared one would race between stage threads)."""
    ws = getattr(_local, "ws", None)
    if ws is None:
        ws = _local.ws = Workspace()
    return ws


def pyramid_levels(reach_cells: int) -> int:
    """Coarse levels needed for a reach of ``reach_cells`` fine cells."""
    levels, r = 0, reach_cells
    while r > TOP_REACH:
        r, levels = -(-r // PYRAMID_K) + 1, levels + 1
    return levels


def grid_side(max_coord: float, levels: int) -> int:
    """Cells along one side for coordinates in [BORDER, max_coord] whose splat reaches floor + 1,
    the interior padded to a multiple of k^levels plus one (every fine cell then lies within 2
    cells of a coarse centre)."""
    interior = int(max_coord) + 2 - BORDER  # floor(max) + 1 is the last corner written
    m = PYRAMID_K ** levels
    interior = -(-(interior - 1) // m) * m + 1
    return interior + 2 * BORDER


def code_unit(a_span_mm: float, step_mm: float, levels: int) -> tuple[float, int]:
    """(a-mm per uint16 code, "no occluder" code) for a depth span and fine step (a-mm per cell):
    the largest step cost of the top level must fit above the far code without wrapping."""
    top_cost = math.sqrt(5.0) * step_mm * PYRAMID_K ** levels
    unit = max(a_span_mm + 2.0 * top_cost, 1e-6) / 65000.0
    return unit, FAR_CODE - int(math.ceil(top_cost / unit)) - 2


def _chamfer(F: np.ndarray, costs: tuple[int, int, int], passes: int, ws: Workspace, tag: str) -> None:
    """In place: ``passes`` 5x5 chamfer min-plus passes on a uint16 grid with a BORDER of far codes.

    Flat shifted slices are contiguous (2-D slices cost ~5x more in numpy); the row wrap-around
    they read is the far border, reset after every pass. Axis, diagonal and knight steps cost
    ``costs``; the diagonal and knight terms read the pass's starting values (Jacobi)."""
    rows, cols = F.shape
    if NATIVE:  # the same passes in C (_kernels.c chamfer), bit for bit
        _kernels.chamfer(F, rows, cols, *costs, passes, ws.get(tag + "old", rows * cols, np.uint16))
        return
    flat = F.reshape(-1)
    size = rows * cols
    lo, hi = 2 * cols, (rows - 2) * cols
    c1, c2, c5 = (np.uint16(c) for c in costs)
    far = F[0, 0]
    h1 = ws.get(tag + "h1", size, np.uint16)  # min of the neighbours 1 column left and right
    h2 = ws.get(tag + "h2", size, np.uint16)  # ... 2 columns left and right
    h1[0] = h1[-1] = far
    h2[:2] = far
    h2[-2:] = far
    t = ws.get(tag + "t", hi - lo, np.uint16)
    u = ws.get(tag + "u", hi - lo, np.uint16)
    inner = flat[lo:hi]
    for _ in range(passes):
        np.minimum(flat[:-2], flat[2:], out=h1[1:-1])
        np.minimum(flat[:-4], flat[4:], out=h2[2:-2])
        np.minimum(flat[lo - cols:hi - cols], flat[lo + cols:hi + cols], out=t)
        np.minimum(t, h1[lo:hi], out=t)
        t += c1
        np.minimum(inner, t, out=inner)
        np.minimum(h1[lo - cols:hi - cols], h1[lo + cols:hi + cols], out=t)
        t += c2
        np.minimum(inner, t, out=inner)
        np.minimum(h2[lo - cols:hi - cols], h2[lo + cols:hi + cols], out=t)
        np.minimum(h1[lo - 2 * cols:hi - 2 * cols], h1[lo + 2 * cols:hi + 2 * cols], out=u)
        np.minimum(t, u, out=t)
        t += c5
        np.minimum(inner, t, out=inner)
        F[:, :BORDER] = far
        F[:, -BORDER:] = far


def propagate(F: np.ndarray, *, step_code: float, reach_cells: int, ws: Workspace, level: int = 0) -> None:
    """In place: the envelope over ``reach_cells`` from the splatted grid F (see the module doc)."""
    costs = tuple(int(math.ceil(step_code * math.sqrt(v))) for v in (1.0, 2.0, 5.0))
    tag = f"L{level}"
    if reach_cells <= TOP_REACH:
        _chamfer(F, costs, reach_cells + 1, ws, tag)  # each pass spreads >= 1 cell every way
        return
    _chamfer(F, costs, PASSES_BEFORE, ws, tag)
    centres = F[BORDER:-BORDER:PYRAMID_K, BORDER:-BORDER:PYRAMID_K]
    C = ws.get(tag + "C", (centres.shape[0] + 2 * BORDER, centres.shape[1] + 2 * BORDER), np.uint16)
    C.fill(F[0, 0])
    C[BORDER:-BORDER, BORDER:-BORDER] = centres
    propagate(C, step_code=step_code * PYRAMID_K, reach_cells=-(-reach_cells // PYRAMID_K) + 1, ws=ws,
              level=level + 1)
    np.minimum(centres, C[BORDER:-BORDER, BORDER:-BORDER], out=centres)
    _chamfer(F, costs, PASSES_AFTER, ws, tag)


def splat_buffer(shape: tuple[int, int], ws: Workspace, tag: str = "") -> np.ndarray:
    """A flat float32 workspace buffer of ``shape`` cells, cleared for :func:`splat`."""
    buf = ws.get(tag + "buf", shape[0] * shape[1], np.float32)
    buf.fill(_SPLAT_FAR)
    return buf


def splat(buf: np.ndarray, cols: int, y: np.ndarray, x: np.ndarray, a_code: np.ndarray, *, step_code: float,
          ws: Workspace) -> None:
    """Min-scatter into ``buf`` (rows of ``cols``) the cone values of points at cell coordinates
    (y rows, x columns; float32, >= BORDER, floor + 1 inside) with depths ``a_code`` (float32
    codes >= 0), in chunks whose temporaries stay in L2 (~3x faster passes than whole arrays).
    ``step_code``: codes per cell across."""
    if NATIVE:
        _kernels.splat(buf, cols, y, x, a_code, float(np.float32(step_code)))
        return
    n = a_code.shape[0]
    m = min(n, CHUNK)
    scratch = [ws.get(f"sp{k}", m, np.float32) for k in range(7)] + [ws.get("sp_idx", m, np.intp)]
    for i in range(0, n, CHUNK):
        j = min(i + CHUNK, n)
        _splat(buf, cols, y[i:j], x[i:j], a_code[i:j], np.float32(step_code), [arr[:j - i] for arr in scratch])


def finish_envelope(buf: np.ndarray, shape: tuple[int, int], *, step_code: float, reach_cells: int,
                    far_code: int, ws: Workspace, tag: str = "") -> np.ndarray:
    """The envelope grid (uint16 codes, ``shape`` with its BORDER) from a splatted buffer. The grid
    is a workspace array: copy it to keep it past the next call with the same ``tag``."""
    np.minimum(buf, np.float32(far_code), out=buf)
    F = ws.get(tag + "F", shape, np.uint16)
    np.copyto(F.reshape(-1), buf, casting="unsafe")  # truncation: codes at most 1 below the value
    finish_codes(F, step_code=step_code, reach_cells=reach_cells, far_code=far_code, ws=ws)
    return F


def finish_codes(F: np.ndarray, *, step_code: float, reach_cells: int, far_code: int, ws: Workspace) -> None:
    """In place: the envelope from a grid of splatted codes (the C kernel's scale_splat writes them
    directly; :func:`finish_envelope` converts a float buffer first): far borders, then the pyramid."""
    F[:BORDER] = far_code
    F[-BORDER:] = far_code
    F[:, :BORDER] = far_code
    F[:, -BORDER:] = far_code
    propagate(F, step_code=step_code, reach_cells=reach_cells, ws=ws)


def cone_envelope(y: np.ndarray, x: np.ndarray, a_code: np.ndarray, *, shape: tuple[int, int], step_code: float,
                  reach_cells: int, far_code: int, ws: Workspace, tag: str = "") -> np.ndarray:
    """:func:`splat` then :func:`finish_envelope` on a fresh buffer of ``shape``."""
    buf = splat_buffer(shape, ws, tag)
    splat(buf, shape[1], y, x, a_code, step_code=step_code, ws=ws)
    return finish_envelope(buf, shape, step_code=step_code, reach_cells=reach_cells, far_code=far_code, ws=ws,
                           tag=tag)


def _splat(buf: np.ndarray, cols: int, y: np.ndarray, x: np.ndarray, a_code: np.ndarray, s: np.float32,
           scratch: list[np.ndarray]) -> None:
    """Exact cone values (codes) at the 4 cell centres around each point, min-scattered into ``buf``
    (``scratch``: 7 float32 and one intp array of the points' length)."""
    fy, fx, t, *sq, idx = scratch
    np.floor(y, out=fy)
    np.floor(x, out=fx)
    np.multiply(fy, np.float32(cols), out=t)
    t += fx  # exact in float32 below 2^24 cells
    np.copyto(idx, t, casting="unsafe")
    np.subtract(y, fy, out=fy)
    np.subtract(x, fx, out=fx)
    # squared distances to the near and far centre along each axis, in codes
    np.multiply(fy, s, out=sq[0])
    np.subtract(s, sq[0], out=sq[1])
    np.multiply(fx, s, out=sq[2])
    np.subtract(s, sq[2], out=sq[3])
    for arr in sq:
        np.square(arr, out=arr)
    for ry, rx, off in ((0, 2, 0), (0, 3, 1), (1, 2, cols), (1, 3, cols + 1)):
        np.add(sq[ry], sq[rx], out=t)
        np.sqrt(t, out=t)
        t += a_code
        np.minimum.at(buf[off:], idx, t)  # a view per corner instead of idx + off
