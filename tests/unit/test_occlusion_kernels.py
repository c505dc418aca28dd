"""The C kernels of the occlusion buffer (service/attention/_kernels.c) against their numpy versions."""

from __future__ import annotations

import math

import numpy as np
import pytest

from gazetable.service.attention import envelope as E
from gazetable.service.attention import occlusion_buffer as OB
from gazetable.service.attention.visibility import occluded_fast
from tests.unit.test_occlusion_envelope import EYE, D, box_scene

K = E._kernels


def test_the_kernels_are_built_by_the_install():
    """setup-dev.sh / install.sh compile them (gcc, python3-dev); without them the buffer runs its
    numpy passes at ~2x the time, which the install must not leave to chance."""
    assert K is not None and E.NATIVE


def _points(rng: np.random.Generator, n: int, rows: int, cols: int) -> tuple[np.ndarray, ...]:
    y = rng.uniform(2, rows - 3, n).astype(np.float32)
    x = rng.uniform(2, cols - 3, n).astype(np.float32)
    a = rng.uniform(0, 60000, n).astype(np.float32)
    return y, x, a


@pytest.mark.parametrize("n", [1, 3, 4, 4099, 20001])  # SIMD groups of 4 and the scalar tail
def test_splat_is_bit_identical_to_the_numpy_splat(n, monkeypatch):
    rng = np.random.default_rng(n)
    rows, cols = 90, 71
    y, x, a = _points(rng, n, rows, cols)
    y[:1] = np.floor(y[:1])  # a point on a cell corner
    ws = E.Workspace()
    got = E.splat_buffer((rows, cols), ws, "c").copy()
    E.splat(got, cols, y, x, a, step_code=37.5, ws=ws)
    monkeypatch.setattr(E, "NATIVE", False)
    want = E.splat_buffer((rows, cols), ws, "n").copy()
    E.splat(want, cols, y, x, a, step_code=37.5, ws=ws)
    assert np.array_equal(got, want)
    assert (got < 1e9).sum() >= min(4, 4 * n) - 3


def test_scale_splat_scales_like_numpy_writes_the_truncated_codes_and_keeps_each_cells_nearest_point(monkeypatch):
    rng = np.random.default_rng(3)
    rows, cols, n, far = 60, 50, 5003, 50000
    y, x, a = (v * np.float32(2.0) for v in _points(rng, n, rows // 2, cols // 2))
    k = (np.float32(0.5), np.float32(1.25), np.float32(0.5), np.float32(0.75), np.float32(0.5), np.float32(2.0))
    ys, xs, as_ = y.copy(), x.copy(), a.copy()
    F = np.full((rows, cols), far, np.uint16)
    rec = np.full(rows * cols, 0xFFFFFFFF, np.uint32)
    K.scale_splat(F, cols, ys, xs, as_, 20.0, *(float(v) for v in k), float(far), rec)
    assert np.array_equal(ys, y * k[0] + k[1]) and np.array_equal(xs, x * k[2] + k[3])
    assert np.array_equal(as_, a * k[4] + k[5])
    # the grid is the numpy splat's float buffer, clipped to far and truncated (finish_envelope)
    buf = E.splat_buffer((rows, cols), E.Workspace(), "n").copy()
    monkeypatch.setattr(E, "NATIVE", False)
    E.splat(buf, cols, ys, xs, as_, step_code=20.0, ws=E.Workspace())
    assert np.array_equal(F.reshape(-1), np.minimum(buf, np.float32(far)).astype(np.uint16))
    # records: the depth code rounded up of each cell's nearest point, its offset in 1/256 cell
    cell = np.floor(ys).astype(np.int64) * cols + np.floor(xs).astype(np.int64)
    best = np.full(rows * cols, np.inf)
    np.minimum.at(best, cell, np.ceil(as_.astype(np.float64)))
    used = np.isfinite(best)
    assert np.array_equal(rec[used] >> 16, best[used].astype(np.uint32))
    assert np.all(rec[~used] == 0xFFFFFFFF)
    for c in np.flatnonzero(used)[:50]:
        owners = np.flatnonzero((cell == c) & (np.ceil(as_) == rec[c] >> 16))
        offs = {(int((ys[i] - np.floor(ys[i])) * 256), int((xs[i] - np.floor(xs[i])) * 256)) for i in owners}
        assert (int(rec[c] >> 8 & 255), int(rec[c] & 255)) in offs


@pytest.mark.parametrize("shape", [(6, 7), (61, 34), (436, 226)])
def test_chamfer_is_bit_identical_to_the_numpy_passes(shape, monkeypatch):
    rng = np.random.default_rng(shape[0])
    F0 = np.full(shape, 60000, np.uint16)
    F0[2:-2, 2:-2] = rng.integers(0, 60000, (shape[0] - 4, shape[1] - 4))
    got, want = F0.copy(), F0.copy()
    E._chamfer(got, (850, 1202, 1901), 3, E.Workspace(), "c")
    monkeypatch.setattr(E, "NATIVE", False)
    E._chamfer(want, (850, 1202, 1901), 3, E.Workspace(), "n")
    assert np.array_equal(got, want) and not np.array_equal(got, F0)


def test_bilinear_less_matches_float32_numpy():
    rng = np.random.default_rng(4)
    rows, cols, n = 80, 64, 10007
    y, x, a = _points(rng, n, rows, cols)
    F = rng.integers(0, 60000, (rows, cols)).astype(np.uint16)
    out = np.empty(n, bool)
    K.bilinear_less(F, rows, cols, x, y, a, 2.0, out)
    iy, ix = np.floor(y).astype(int), np.floor(x).astype(int)
    wy, wx, Ff, one = y - iy.astype(np.float32), x - ix.astype(np.float32), F.astype(np.float32), np.float32(1)
    top = (one - wx) * Ff[iy, ix] + wx * Ff[iy, ix + 1]
    bot = (one - wx) * Ff[iy + 1, ix] + wx * Ff[iy + 1, ix + 1]
    assert np.array_equal(out, ((one - wy) * top + wy * bot) < a - np.float32(2.0))
    assert 0.2 < out.mean() < 0.8


def test_project_matches_the_float64_transform_and_reports_non_finite_points():
    rng = np.random.default_rng(5)
    P = rng.uniform(-800, 800, (1001, 3))
    M = rng.normal(size=(3, 4))
    cols = [np.empty(len(P), np.float32) for _ in range(3)]
    ext = K.project(P, *M.reshape(-1).tolist(), *cols)
    want = (P @ M[:, :3].T + M[:, 3]).astype(np.float32)
    for r in range(3):
        assert np.array_equal(cols[r], want[:, r])
        assert ext[2 * r] == want[:, r].min() and ext[2 * r + 1] == want[:, r].max()
    P[500, 1] = np.nan
    assert all(math.isnan(v) for v in K.project(P, *M.reshape(-1).tolist(), *cols))


def test_bad_arguments_name_what_is_wrong():
    ok = np.zeros(8, np.float32)
    buf = np.full(100, 1e9, np.float32)
    with pytest.raises(ValueError, match="buf"):
        K.splat(np.zeros(100), 10, ok, ok, ok, 1.0)  # float64 buffer
    with pytest.raises(ValueError, match="writable"):
        K.splat(np.frombuffer(buf.tobytes(), np.float32), 10, ok, ok, ok, 1.0)  # read-only
    with pytest.raises(ValueError, match="one length"):
        K.splat(buf, 10, ok, ok[:4], ok, 1.0)
    far = ok.copy()
    far[6] = 9.5  # x beyond the last full cell of a 10-column grid
    with pytest.raises(IndexError, match="point 6"):
        K.splat(buf, 10, ok + 2, far, ok, 1.0)
    nan = ok + 2
    nan[1] = np.nan
    with pytest.raises(IndexError, match="point 1"):
        K.bilinear_less(np.zeros((10, 10), np.uint16), 10, 10, nan, ok + 2, ok, 1.0, np.empty(8, bool))
    with pytest.raises(ValueError, match="points"):
        K.project(np.zeros((8, 3), np.float32), *([0.0] * 12), ok, ok, ok)
    a, key = np.zeros(8), np.full(8, 4, np.int64)
    table = (np.arange(8, dtype=np.int64), np.zeros(9, np.int64), np.zeros(9, np.int64))
    with pytest.raises(ValueError, match="slab bounds"):
        K.exact_hits(a, a, a, None, key, *table, 3, 0, 9, 0.1, 0.0, np.zeros(8, bool))  # i1 beyond the points
    with pytest.raises(IndexError, match="cell table"):
        K.exact_hits(a, a, a, None, key + 4, *table, 3, 0, 8, 0.1, 0.0, np.zeros(8, bool))
    with pytest.raises(ValueError, match="labels"):
        K.exact_hits(a, a, a, np.zeros(8, np.int32), key, *table, 3, 0, 8, 0.1, 0.0, np.zeros(8, bool))


def test_the_apex_check_only_adds_points_the_definition_hides(monkeypatch):
    """On a voxel lattice with a sightline along a lattice direction ((3, 0, -1)), lines of points
    lie straight behind each other; the exact apex test finds those the bilinear read misses,
    and every point it adds is hidden by the definition (reference rows)."""
    rng = np.random.default_rng(6)
    S = box_scene(rng, 150000, boxes=6, box_mm=(40.0, 140.0), voxel_mm=1.6384)
    assert len(S) > 60000  # the 1.5 mm cells of a large cloud
    with_apex = occluded_fast(S, EYE, D, theta_deg=5)
    monkeypatch.setattr(OB, "APEX_CHECK", False)
    without = occluded_fast(S, EYE, D, theta_deg=5)
    added = np.flatnonzero(with_apex & ~without)
    assert not np.any(without & ~with_apex)  # the check only ever hides more
    assert len(added) > 0.002 * len(S)
    rows = np.r_[added[:300], rng.choice(len(S), 300, replace=False)]
    ref = _rows_reference(S, rows, 5.0)
    assert ref[:min(300, len(added))].all()
    assert (ref == with_apex[rows]).mean() > (ref == without[rows]).mean()


def _rows_reference(S: np.ndarray, rows: np.ndarray, theta_deg: float) -> np.ndarray:
    """occluded_reference's definition for the points ``rows`` against all of S."""
    B = np.array([D, np.cross(D, [0.0, 0.0, 1.0]), np.zeros(3)])
    B[1] /= np.linalg.norm(B[1])
    B[2] = np.cross(B[0], B[1])
    c = (S - EYE) @ B.T
    tan_t = math.tan(math.radians(theta_deg))
    out = np.zeros(len(rows), bool)
    for i0 in range(0, len(rows), 32):
        q = c[rows[i0:i0 + 32]]
        da = q[:, None, 0] - c[None, :, 0]
        dw2 = ((q[:, None, 1:] - c[None, :, 1:]) ** 2).sum(-1)
        out[i0:i0 + 32] = ((da > 0) & (dw2 < (tan_t * da) ** 2)).any(axis=1)
    return out
