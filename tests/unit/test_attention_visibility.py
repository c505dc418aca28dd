"""Visibility cone (seed 000 Eq. 4) and occlusion, reference vs fast (issue 5 item 3)."""

from __future__ import annotations

import math
from functools import partial

import numpy as np
import pytest

from gazetable.service.attention import envelope
from gazetable.service.attention.visibility import (attended_points, gaussian_weights, occluded_exact,
                                                    occluded_fast, occluded_reference, visible_mask)

BUFFER = partial(occluded_fast, exact_max_pairs=0)  # the envelope buffer even for a few points

EYE = np.array([-650.0, 0.0, 300.0])
D = np.array([900.0, 0.0, -300.0]) / np.linalg.norm([900.0, 0.0, -300.0])


def _parts(rng: np.random.Generator, n: int) -> list[np.ndarray]:
    """Dense samples of a table top, then of six boxes (occluders) standing on it."""
    parts = [np.c_[rng.uniform(-600, 600, n // 2), rng.uniform(-400, 400, n // 2), np.zeros(n // 2)]]
    for _ in range(6):
        c = np.r_[rng.uniform(-300, 500), rng.uniform(-300, 300), 0.0]
        s = rng.uniform(40, 120, 3)
        m = n // 12
        p = rng.uniform(-0.5, 0.5, (m, 3)) * s
        f = rng.integers(0, 3, m)
        p[np.arange(m), f] = np.sign(p[np.arange(m), f]) * s[f] / 2
        parts.append(p + c + [0, 0, s[2] / 2])
    return parts


def _cloud(rng: np.random.Generator, n: int, voxel_mm: float = 4.0) -> np.ndarray:
    """A table top and boxes (occluders), sampled densely then voxelised like the map."""
    return np.unique(np.round(np.concatenate(_parts(rng, n)) / voxel_mm), axis=0) * voxel_mm


def test_visible_mask_matches_the_definition():
    pts = np.array([EYE + 100 * D, EYE - 100 * D, EYE + 100 * D + [0, 0, 50.0], EYE + 1000 * D + [0, 100.0, 0]])
    tan_e = math.tan(math.radians(10))
    vis = visible_mask(pts, EYE, D, epsilon_deg=10, radius_mm=0.0)
    # straight ahead yes; behind no; 50 mm across at 100 mm along: 0.5 > tan(10) no; 100 at 1000: 0.1 < 0.176 yes
    assert vis.tolist() == [True, False, 50 / 100 > tan_e and False, True]
    assert visible_mask(pts[2:3], EYE, D, epsilon_deg=10, radius_mm=40.0)[0]  # the r term widens the cone
    assert not visible_mask(np.full((1, 3), np.nan), EYE, D, epsilon_deg=10)[0]


def test_point_directly_behind_an_occluder_is_hidden_and_the_front_one_is_not():
    front = EYE + 500 * D
    back = EYE + 700 * D + np.array([0, 5.0, 0])  # 5 mm across at 200 mm behind: inside a 5 deg cone
    side = EYE + 700 * D + np.array([0, 60.0, 0])  # 60 mm across: outside tan(5) * 200 = 17.5 mm
    pts = np.stack([front, back, side])
    for fn in (occluded_reference, occluded_exact, occluded_fast, BUFFER):
        assert fn(pts, EYE, D, theta_deg=5).tolist() == [False, True, False], fn


def test_reference_does_not_depend_on_order():
    rng = np.random.default_rng(1)
    pts = _cloud(rng, 12000)
    S = pts[visible_mask(pts, EYE, D, epsilon_deg=15)]
    perm = rng.permutation(len(S))
    a = occluded_reference(S, EYE, D, theta_deg=5, block=512)
    b = occluded_reference(S[perm], EYE, D, theta_deg=5, block=512)
    assert np.array_equal(a[perm], b)
    assert 0.05 < a.mean() < 0.95  # the scene really has occlusion


def _labelled_cloud(rng: np.random.Generator, n: int, voxel_mm: float = 4.0) -> tuple[np.ndarray, np.ndarray]:
    """Like _cloud, voxelised per part, with labels: -1 for the table, 0..5 for the boxes."""
    parts = _parts(rng, n)
    vox = [np.unique(np.round(p / voxel_mm), axis=0) * voxel_mm for p in parts]
    labels = np.concatenate([np.full(len(v), k - 1) for k, v in enumerate(vox)])
    return np.concatenate(vox), labels


@pytest.mark.parametrize("native", [True, False], ids=["kernels", "numpy"])
@pytest.mark.parametrize("seed", [0, 2])
def test_fast_agrees_with_reference(seed, native, monkeypatch):
    """Issue goal: >= 99 % on random clouds with occluders (measured 99.4-99.5 %), with the C
    kernels and with the numpy passes."""
    monkeypatch.setattr(envelope, "NATIVE", native)
    rng = np.random.default_rng(seed)
    pts = _cloud(rng, 60000)
    S = pts[visible_mask(pts, EYE, D, epsilon_deg=15)]
    ref = occluded_reference(S, EYE, D, theta_deg=5, block=512)
    fast = occluded_fast(S, EYE, D, theta_deg=5)
    assert ref.any() and (~ref).any()
    assert (ref == fast).mean() >= 0.99


@pytest.mark.parametrize("native", [True, False], ids=["kernels", "numpy"])
@pytest.mark.parametrize("seed", [0, 5])
def test_labels_stop_self_occlusion_and_fast_agrees(seed, native, monkeypatch):
    """An object never hides itself; other boxes and the table still hide it (reference and fast)."""
    monkeypatch.setattr(envelope, "NATIVE", native)
    rng = np.random.default_rng(seed)
    pts, lab = _labelled_cloud(rng, 60000)
    m = visible_mask(pts, EYE, D, epsilon_deg=15)
    S, L = pts[m], lab[m]
    plain = occluded_reference(S, EYE, D, theta_deg=5)
    ref = occluded_reference(S, EYE, D, theta_deg=5, labels=L)
    fast = occluded_fast(S, EYE, D, theta_deg=5, labels=L)
    assert not np.any(ref & ~plain)  # labels only ever remove occluders
    assert ref[L >= 0].mean() < plain[L >= 0].mean() - 0.1  # the boxes' own faces no longer count
    assert ref[L >= 0].any()  # ... but boxes behind other boxes stay hidden
    assert (ref == fast).mean() >= 0.99


def test_two_parallel_plates_same_label_do_not_occlude_each_other():
    front = np.stack([EYE + 500 * D + [0, y, z] for y in (-4.0, 0.0, 4.0) for z in (-4.0, 0.0, 4.0)])
    back = front + 60 * D
    pts = np.concatenate([front, back])
    same = np.zeros(len(pts), dtype=np.int64)
    other = np.r_[np.zeros(len(front), np.int64), np.ones(len(back), np.int64)]
    for fn in (occluded_reference, occluded_exact, occluded_fast, BUFFER):
        assert fn(pts, EYE, D, theta_deg=5)[len(front):].all()
        assert not fn(pts, EYE, D, theta_deg=5, labels=same).any()
        assert fn(pts, EYE, D, theta_deg=5, labels=other)[len(front):].all()
    for fn in (occluded_fast, BUFFER):
        with pytest.raises(ValueError, match="labels"):
            fn(pts, EYE, D, theta_deg=5, labels=np.zeros(3, np.int64))


@pytest.mark.parametrize("native", [True, False], ids=["kernels", "numpy"])
@pytest.mark.parametrize("seed,theta_deg,gap_mm", [(0, 5.0, 0.0), (3, 2.0, 12.0)])
def test_exact_decides_exactly_as_the_reference(seed, theta_deg, gap_mm, native, monkeypatch):
    """Candidate pairs only, the reference's arithmetic: the same answer point for point (the C
    kernel's pair test and the numpy pair arrays)."""
    monkeypatch.setattr(envelope, "NATIVE", native)
    rng = np.random.default_rng(seed)
    pts, lab = _labelled_cloud(rng, 40000, voxel_mm=15.0)  # a coarse map: ~2400 points in the cone
    m = visible_mask(pts, EYE, D, epsilon_deg=15)
    S, L = pts[m], lab[m]
    assert 800 < len(S) < 4000
    for labels in (None, L):
        ref = occluded_reference(S, EYE, D, theta_deg=theta_deg, gap_mm=gap_mm, labels=labels)
        assert ref.any() and (~ref).any()
        assert np.array_equal(occluded_exact(S, EYE, D, theta_deg=theta_deg, gap_mm=gap_mm, labels=labels), ref)
        assert np.array_equal(occluded_fast(S, EYE, D, theta_deg=theta_deg, gap_mm=gap_mm, labels=labels,
                                            exact_max_pairs=10**7), ref)
    # too many candidate pairs: no answer, and occluded_fast falls back to the buffer
    assert occluded_exact(S, EYE, D, theta_deg=theta_deg, gap_mm=gap_mm, max_pairs=len(S)) is None
    assert (occluded_fast(S, EYE, D, theta_deg=theta_deg, gap_mm=gap_mm, exact_max_pairs=len(S))
            == occluded_reference(S, EYE, D, theta_deg=theta_deg, gap_mm=gap_mm)).mean() >= 0.98


def test_attended_points_is_the_cone_then_occlusion_then_weights():
    rng = np.random.default_rng(4)
    pts, lab = _labelled_cloud(rng, 8000, voxel_mm=15.0)  # ~1500 in the cone: the exact path
    pts = np.r_[pts, [[np.nan, 0.0, 0.0]]]  # a NaN point is never visible
    lab = np.r_[lab, -1]
    w = attended_points(pts, EYE, D, epsilon_deg=15, theta_deg=2, sigma_deg=4, gap_mm=12.0, labels=lab)
    vis = visible_mask(pts, EYE, D, epsilon_deg=15)
    idx = np.flatnonzero(vis)
    hidden = occluded_reference(pts[idx], EYE, D, theta_deg=2, gap_mm=12.0, labels=lab[idx])
    want = np.zeros(len(pts), np.float32)
    want[idx[~hidden]] = gaussian_weights(pts[idx[~hidden]], EYE, D, sigma_deg=4)
    assert hidden.any() and np.array_equal(w, want)


def test_weights_fall_with_angle_and_hidden_points_get_none():
    pts = np.stack([EYE + 500 * D, EYE + 500 * D + [0, 50.0, 0], EYE + 800 * D])
    w = gaussian_weights(pts, EYE, D, sigma_deg=5)
    assert w[0] == pytest.approx(1.0) and 0 < w[1] < w[0]
    att = attended_points(pts, EYE, D, epsilon_deg=15, theta_deg=5, sigma_deg=5)
    assert att[0] > 0 and att[2] == 0.0  # the far point sits behind the near one


def test_bad_direction_is_a_clear_error():
    with pytest.raises(ValueError, match="sightline direction"):
        visible_mask(np.zeros((1, 3)), EYE, np.array([np.nan, 0, 0]), epsilon_deg=10)


def test_stage_point_labels_mark_object_boxes_only():
    from gazetable.core.types import TableObject
    from gazetable.service.attention.prepared import point_labels
    ball = TableObject("obj1", "red ball", (0.0, 0.0, 30.0), (60.0, 60.0, 60.0), (-0.1, 0.3), 100.0, 0)
    robot = TableObject("robot", "robot", (400.0, 0.0, 300.0), (200.0, 200.0, 200.0), (0.0, 0.0), 300.0, 0,
                        kind="robot")
    pts = np.array([[0.0, 0.0, 30.0], [0.0, 38.0, 30.0], [0.0, 45.0, 30.0], [400.0, 0.0, 300.0]])
    # inside; within the 10 mm margin; outside; inside a static target (never labelled)
    assert point_labels(pts, [ball, robot]).tolist() == [0, 0, -1, -1]
