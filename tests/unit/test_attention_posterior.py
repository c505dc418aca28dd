"""Posterior (seed 001 Eq. 3), the gaze error model and the learned prior (issue 5 item 4)."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest

from gazetable.core.types import ELSEWHERE, GazeRay
from gazetable.drivers.twin.observation import NoiseModel
from gazetable.service.attention.posterior import GazeErrorModel, TargetSet, gaze_likelihood, posterior
from gazetable.service.attention.prior import PRIOR_KEY, ObjectPrior, PriorBook, features, fit_gmm
from gazetable.service.store import Store

EYE = np.array([-650.0, 0.0, 300.0])
CENTRES = np.array([[-250.0, -100.0, 30.0], [-250.0, 100.0, 30.0], [650.0, 0.0, 350.0]])


def _targets(prior=(1.0, 1.0, 1.0), sal=(1.0, 1.0, 1.0)) -> TargetSet:
    return TargetSet(("a", "b", "robot"), CENTRES, np.array([30.0, 30.0, 90.0]), np.array(sal), np.array(prior))


def _ray(target, *, yaw=0.0, origin=EYE, t_ns=1) -> GazeRay:
    d = np.asarray(target, dtype=float) - origin
    d = d / np.linalg.norm(d)
    return GazeRay(t_ns, tuple(origin), tuple(d), 0.9, "cam", head_yaw_deg=yaw)


def test_ray_at_a_target_makes_it_the_map():
    for i, tid in enumerate(("a", "b", "robot")):
        est = posterior(_ray(CENTRES[i]), _targets())
        assert est.map_target == tid and est.map_probability > 0.6
        assert sum(est.posterior.values()) == pytest.approx(1.0)


def test_prior_and_saliency_break_a_tie():
    mid = (CENTRES[0] + CENTRES[1]) / 2
    assert posterior(_ray(mid), _targets(prior=(1.0, 4.0, 1.0))).map_target == "b"
    assert posterior(_ray(mid), _targets(sal=(4.0, 1.0, 1.0))).map_target == "a"


@pytest.mark.parametrize("ray", [
    GazeRay(1, (np.nan, 0.0, 0.0), (1.0, 0.0, 0.0), 0.9, "cam"),
    GazeRay(1, tuple(EYE), (0.0, 0.0, 0.0), 0.9, "cam"),
    _ray(EYE + np.array([-1000.0, 0.0, 500.0])),  # pointing away from the table
    _ray(CENTRES[2] + [10.0, 0.0, 0.0], origin=CENTRES[2]),  # from inside the robot head... only it ahead
    None,
])
def test_bad_rays_go_elsewhere_with_low_confidence(ray):
    est = posterior(ray, _targets())
    assert est.posterior.get("robot", 0.0) == 0.0  # a ray from inside a target says nothing about it
    if ray is None or not np.all(np.isfinite(ray.origin_mm)) or ray.direction == (0.0, 0.0, 0.0) \
            or ray.direction[0] < 0:
        assert est.map_target == ELSEWHERE and est.gaze_confidence == 0.0


def test_sigma_grows_with_yaw_and_extrapolates_linearly():
    m = GazeErrorModel()
    h0, v0 = m.sigma_deg(0.0)
    h30, v30 = m.sigma_deg(30.0)
    h45, _ = m.sigma_deg(-45.0)
    assert float(h0) == pytest.approx(1.25 * 4.21) and float(v30) == pytest.approx(1.25 * 13.48)
    assert float(h45) == pytest.approx(1.25 * (8.28 + (8.28 - 5.49)))
    n = NoiseModel()  # the twin keeps its own copy (drivers may not import service)
    assert (n.yaw_deg, n.mae_h_deg, n.mae_v_deg, n.sigma_per_mae) == (m.yaw_deg, m.mae_h_deg, m.mae_v_deg, m.sigma_per_mae)
    assert np.allclose(n.sigma_deg(np.array([0, 20, 60])), m.sigma_deg(np.array([0, 20, 60])))


def test_em_finds_two_clusters():
    rng = np.random.default_rng(0)
    x = np.r_[rng.normal(-3, 0.3, (100, 3)), rng.normal(3, 0.3, (100, 3))]
    w, mu, _ = fit_gmm(x, components=2)
    assert sorted(np.round(mu[:, 0]).tolist()) == [-3.0, 3.0]
    assert np.allclose(w, 0.5, atol=0.05)


def test_prior_starts_uniform_and_learns_from_confirmations():
    p = ObjectPrior()
    red_small, blue_big = features((-0.1, 0.25), 70.0), features((0.25, -0.1), 250.0)
    feats = np.stack([red_small, blue_big])
    assert np.allclose(p.probabilities(feats), 0.5)
    for _ in range(8):
        p.learn((-0.1, 0.25), 70.0)
    probs = p.probabilities(feats)
    assert probs[0] > 0.85 and probs.sum() == pytest.approx(1.0)
    again = ObjectPrior.from_json(p.to_json(), where="t")
    assert np.allclose(again.probabilities(feats), probs)


def test_corrupt_stored_prior_is_reported_and_reset_without_touching_others(tmp_path):
    store = Store(tmp_path / "g.sqlite")
    try:
        good = ObjectPrior()
        good.learn((0.2, 0.1), 100.0)
        store.set_child_param("C001", PRIOR_KEY, good.to_json())
        store.set_child_param("C002", PRIOR_KEY, json.dumps({"version": 1, "samples": [[1, 2]]}))
        book = PriorBook(store)
        assert len(book.get("C001").samples) == 1
        bad = book.get("C002")
        assert bad.samples == [] and any("C002" in m and "samples" in m for m in book.problems)
        assert json.loads(store.get_child_param("C002", PRIOR_KEY))["samples"] == []
        assert json.loads(store.get_child_param("C001", PRIOR_KEY))["samples"] == good.samples
        book.learn("C001", (0.2, 0.1), 100.0)
        assert len(json.loads(store.get_child_param("C001", PRIOR_KEY))["samples"]) == 2
    finally:
        store.close()


def test_prior_exponent_softens_the_learned_density_but_keeps_its_order():
    p = ObjectPrior()
    for uv, size in (((-0.1, 0.25), 70.0), ((-0.1, 0.25), 80.0), ((0.25, -0.1), 200.0)):
        p.learn(uv, size)
    feats = np.stack([features((-0.1, 0.25), 75.0), features((0.25, -0.1), 200.0), features((0.0, 0.0), 120.0)])
    plain, soft = p.probabilities(feats, exponent=1.0), p.probabilities(feats, exponent=0.5)
    assert np.allclose(p.probabilities(feats), plain)  # the default power is 1 since the likelihood is a density
    assert soft.sum() == pytest.approx(1.0)
    assert np.argsort(plain).tolist() == np.argsort(soft).tolist()
    assert soft.max() < plain.max() and soft.min() > plain.min()


def test_likelihood_is_a_density_so_a_large_target_no_longer_draws_its_neighbours_rays():
    """A ray at a small object beside a large one: the flat-core model gave the large one its peak
    density across its whole width and took the ray; the aim-point spread keeps it with the small
    one, and each target's likelihood integrates to ~1 over ray directions."""
    o = np.zeros(3)
    centres = np.array([[500.0, 0.0, 0.0], [500.0, 100.0, 0.0]])  # 11.3 deg apart
    radii = np.array([25.0, 130.0])  # 2.9 and 14.6 deg
    d = centres[0] / np.linalg.norm(centres[0])
    flat = gaze_likelihood(o, d, centres, radii, sigma_h_deg=5.0, sigma_v_deg=7.0, aim_spread=None)
    dens = gaze_likelihood(o, d, centres, radii, sigma_h_deg=5.0, sigma_v_deg=7.0)
    assert flat[1] >= flat[0] and dens[0] > 2 * dens[1]
    total = np.zeros(2)
    for y in np.radians(np.arange(-50.0, 51.0)):  # 1 deg steps; each sample weighs cos(pitch) deg^2
        for p in np.radians(np.arange(-50.0, 51.0)):
            ray = np.array([math.cos(p) * math.cos(y), math.cos(p) * math.sin(y), math.sin(p)])
            total += gaze_likelihood(o, ray, centres, radii, sigma_h_deg=5.0, sigma_v_deg=7.0) * math.cos(p)
    assert np.allclose(total, 1.0, atol=0.05)
