"""The cone-envelope grid and the buffer occlusion path (envelope.py, occlusion_buffer.py; issue 5 item 3)."""

from __future__ import annotations

import math
import threading
from functools import partial

import numpy as np
import pytest

from gazetable.service.attention import envelope as E
from gazetable.service.attention.visibility import occluded_fast, occluded_reference, visible_mask

BUFFER = partial(occluded_fast, exact_max_pairs=0)  # the envelope buffer even for a few points
EYE = np.array([-650.0, 0.0, 300.0])
D = np.array([900.0, 0.0, -300.0]) / np.linalg.norm([900.0, 0.0, -300.0])


@pytest.fixture(autouse=True, params=[True, False], ids=["kernels", "numpy"])
def _path(request, monkeypatch):
    """Every test here on both paths: the C kernels and the numpy passes they replace."""
    monkeypatch.setattr(E, "NATIVE", request.param)


def _exact_grid(y: np.ndarray, x: np.ndarray, a: np.ndarray, shape: tuple[int, int], step: float) -> np.ndarray:
    gy, gx = np.mgrid[0:shape[0], 0:shape[1]]
    return np.min(a[None, None, :] + step * np.hypot(gy[..., None] - y, gx[..., None] - x), axis=2)


@pytest.mark.parametrize("seed,step_code,reach", [(0, 40.0, 80), (1, 120.0, 80), (2, 60.0, 5)])
def test_envelope_never_drops_below_the_true_cones_and_stays_close(seed, step_code, reach):
    """Upper bound (no point hidden by a too short path) within ~3 cells' cost of the exact envelope,
    through 0, 2 or 3 pyramid levels."""
    rng = np.random.default_rng(seed)
    y = rng.uniform(2, 90, 300).astype(np.float32)
    x = rng.uniform(2, 70, 300).astype(np.float32)
    a = rng.uniform(0, 20000, 300).astype(np.float32)
    levels = E.pyramid_levels(reach)
    shape = (E.grid_side(float(y.max()), levels), E.grid_side(float(x.max()), levels))
    far = E.FAR_CODE - int(math.ceil(math.sqrt(5) * step_code * E.PYRAMID_K ** levels)) - 2
    F = E.cone_envelope(y, x, a, shape=shape, step_code=step_code, reach_cells=reach, far_code=far,
                        ws=E.Workspace()).astype(np.float64)
    exact = np.minimum(_exact_grid(y, x, a, shape, step_code), far)
    inner = (slice(E.BORDER, -E.BORDER), slice(E.BORDER, -E.BORDER))
    assert (F - exact)[inner].min() >= -1.0  # truncation to a code, never a shorter path
    # where the points are (the padding beyond is never read), within the reach: the chamfer
    # pyramid's ~2 % of the distance plus the coarse detours (measured <= 3.2 and 0.5 cells' cost)
    diff = (F - exact)[2:92, 2:72]
    near = (exact[2:92, 2:72] - a.min()) <= reach * step_code
    assert diff[near].max() <= 4 * step_code
    assert diff[near].mean() <= 0.6 * step_code


def test_grid_side_pads_for_every_level():
    for levels in (0, 1, 2):
        for top in (7.3, 40.0, 97.9):
            side = E.grid_side(top, levels)
            interior = side - 2 * E.BORDER
            assert (interior - 1) % E.PYRAMID_K ** levels == 0
            assert int(top) + 1 <= side - E.BORDER - 1  # floor + 1 of the largest coordinate is inside


def box_scene(rng: np.random.Generator, n: int, *, boxes: int = 4, box_mm: tuple[float, float] = (40.0, 120.0),
              voxel_mm: float = 3.0) -> np.ndarray:
    """A table top and ``boxes`` boxes, voxelised at ``voxel_mm``, the visible set of a 15 deg cone."""
    parts = [np.c_[rng.uniform(-600, 600, n), rng.uniform(-400, 400, n), np.zeros(n)]]
    m = n // boxes
    for _ in range(boxes):
        c = np.r_[rng.uniform(-300, 500), rng.uniform(-300, 300), 0.0]
        s = rng.uniform(*box_mm, 3)
        p = rng.uniform(-0.5, 0.5, (m, 3)) * s
        f = rng.integers(0, 3, m)
        p[np.arange(m), f] = np.sign(p[np.arange(m), f]) * s[f] / 2
        parts.append(p + c + [0, 0, s[2] / 2])
    pts = np.unique(np.round(np.concatenate(parts) / voxel_mm), axis=0) * voxel_mm
    return pts[visible_mask(pts, EYE, D, epsilon_deg=15)]


def test_buffer_is_order_independent_across_chunks():
    """More points than a chunk and not a whole number of remap rows: permuting the input permutes
    the answer exactly (min-scatter and per-point reads do not depend on order)."""
    rng = np.random.default_rng(7)
    S = box_scene(rng, 30000)
    S = S[:E.CHUNK + 1037] if len(S) > E.CHUNK + 1037 else S
    assert len(S) > E.CHUNK and len(S) % 1024
    perm = rng.permutation(len(S))
    a = BUFFER(S, EYE, D, theta_deg=5)
    b = BUFFER(S[perm], EYE, D, theta_deg=5)
    assert np.array_equal(a[perm], b)
    assert 0.05 < a.mean() < 0.95


def test_reused_workspace_gives_the_same_answer_as_a_fresh_one():
    """The per-thread arrays grow and are sliced per call: a large cloud, then a small one, then
    the large one again answer as in a new thread (a fresh workspace)."""
    rng = np.random.default_rng(8)
    big, small = box_scene(rng, 40000), box_scene(rng, 3000)
    first = [BUFFER(c, EYE, D, theta_deg=5) for c in (big, small, big)]
    fresh: list[np.ndarray] = []
    th = threading.Thread(target=lambda: fresh.extend(BUFFER(c, EYE, D, theta_deg=5) for c in (small, big)))
    th.start()
    th.join()
    assert np.array_equal(first[1], fresh[0]) and np.array_equal(first[0], fresh[1])
    assert np.array_equal(first[0], first[2])


def test_two_threads_at_once_answer_as_one():
    rng = np.random.default_rng(9)
    clouds = [box_scene(rng, 20000) for _ in range(2)]
    serial = [BUFFER(c, EYE, D, theta_deg=5) for c in clouds]
    got: dict[int, list[np.ndarray]] = {0: [], 1: []}

    def run(k: int) -> None:
        for _ in range(3):
            got[k].append(BUFFER(clouds[k], EYE, D, theta_deg=5))

    threads = [threading.Thread(target=run, args=(k,)) for k in (0, 1)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    for k in (0, 1):
        assert all(np.array_equal(g, serial[k]) for g in got[k])


def test_degenerate_inputs():
    assert BUFFER(np.zeros((0, 3)), EYE, D, theta_deg=5).shape == (0,)
    assert BUFFER((EYE + 500 * D)[None], EYE, D, theta_deg=5).tolist() == [False]
    # all at one depth along d: no cone apex is nearer than another, nothing is hidden
    e1 = np.cross(D, [0.0, 0.0, 1.0])
    e1 /= np.linalg.norm(e1)
    e2 = np.cross(D, e1)
    g = np.linspace(-50, 50, 40)
    plane = EYE + 600 * D + g[:, None, None] * e1 + g[None, :, None] * e2
    assert not BUFFER(plane.reshape(-1, 3), EYE, D, theta_deg=5).any()
    for bad in (np.nan, np.inf):
        pts = np.stack([EYE + 500 * D, EYE + 700 * D, [bad, 0.0, 0.0]])
        with pytest.raises(ValueError, match="finite"):
            BUFFER(pts, EYE, D, theta_deg=5)


def test_long_depth_span_and_narrow_cone_do_not_wrap_the_codes():
    """Depths over 4 m with a 1 deg cone: the largest step cost stays clear of the uint16 ceiling,
    and the buffer still agrees with the reference."""
    rng = np.random.default_rng(10)
    a = rng.uniform(100, 4500, 6000)
    w = rng.normal(0, 3.0, (6000, 2))  # a thin tube along d: many long, narrow occlusions
    e1 = np.cross(D, [0.0, 0.0, 1.0])
    e1 /= np.linalg.norm(e1)
    e2 = np.cross(D, e1)
    pts = EYE + a[:, None] * D + w[:, :1] * e1 + w[:, 1:] * e2
    ref = occluded_reference(pts, EYE, D, theta_deg=1.0)
    fast = BUFFER(pts, EYE, D, theta_deg=1.0)
    assert 0.2 < ref.mean() < 0.99
    assert (ref == fast).mean() >= 0.98
