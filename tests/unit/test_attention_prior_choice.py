"""The prior's choice-model fit (issue 5 item 4): weights by the conditional likelihood of the
choices given the whole table, stored tables, and backward compatibility with version 1."""

from __future__ import annotations

import json

import numpy as np
import pytest

from gazetable.service.attention.prior import (PRIOR_KEY, ObjectPrior, PriorBook, _choice_objective, _logpdf,
                                               features, fit_choice_weights, fit_gmm)
from gazetable.service.store import Store

RED, BLUE = (-0.10, 0.25), (0.25, -0.10)


def _biased_stream(prior: ObjectPrior, *, trials: int, seed: int, with_tables: bool) -> None:
    """Tables of 8 red and 2 blue objects; the child likes each blue one 4x as much as a red one, so
    it picks a red object 8 / 16 = 50 % of the time although blue is the preferred colour."""
    rng = np.random.default_rng(seed)
    for _ in range(trials):
        uvs = [RED] * 8 + [BLUE] * 2
        jitter = rng.normal(0.0, 0.01, (10, 2))
        sizes = rng.uniform(90.0, 110.0, 10)
        pref = np.array([1.0] * 8 + [4.0] * 2)
        i = int(rng.choice(10, p=pref / pref.sum()))
        table = [((uvs[j][0] + jitter[j, 0], uvs[j][1] + jitter[j, 1]), float(sizes[j])) for j in range(10)]
        others = [table[j] for j in range(10) if j != i] if with_tables else []
        prior.learn(*table[i], others=others)


def test_choice_fit_recovers_a_preference_that_em_on_chosen_objects_gets_wrong():
    feats = np.stack([features(RED, 100.0), features(BLUE, 100.0)])
    choice, chosen_only = ObjectPrior(), ObjectPrior()
    _biased_stream(choice, trials=120, seed=3, with_tables=True)
    _biased_stream(chosen_only, trials=120, seed=3, with_tables=False)
    assert choice.samples == chosen_only.samples
    p_em = chosen_only.probabilities(feats, exponent=1.0)
    p_cl = choice.probabilities(feats, exponent=1.0)
    # chosen objects alone: red and blue about equally often -> no preference for blue
    assert p_em[1] < 0.6
    # the choice model sees that blue wins against four times as many red ones (truth 4 / 5 = 0.8;
    # the shipped Dirichlet prior shrinks the weights toward equal, a weak one hardly)
    assert p_cl[1] > 0.65 and p_cl[1] - p_em[1] > 0.15 and p_cl.sum() == pytest.approx(1.0)
    weak = ObjectPrior(alpha=1.0)
    _biased_stream(weak, trials=120, seed=3, with_tables=True)
    assert weak.probabilities(feats, exponent=1.0)[1] == pytest.approx(0.8, abs=0.05)


def test_choice_objective_gradient_and_hessian_match_finite_differences():
    rng = np.random.default_rng(0)
    lnk = rng.normal(0.0, 2.0, (7, 5, 3))
    lnk[2, 3:] = -np.inf  # a smaller table, padded
    a = rng.normal(0.0, 1.0, 3)
    _, grad, hess = _choice_objective(a, lnk, 4.0)
    eps = 1e-6
    num_g = [(_choice_objective(a + eps * e, lnk, 4.0)[0] - _choice_objective(a - eps * e, lnk, 4.0)[0]) / (2 * eps)
             for e in np.eye(3)]
    num_h = [(_choice_objective(a + eps * e, lnk, 4.0)[1] - _choice_objective(a - eps * e, lnk, 4.0)[1]) / (2 * eps)
             for e in np.eye(3)]
    assert np.allclose(grad, num_g, atol=1e-6) and np.allclose(hess, np.array(num_h), atol=1e-5)


def test_choice_weights_are_the_maximum_and_shrink_toward_equal():
    rng = np.random.default_rng(5)
    chosen = rng.normal(0.0, 2.0, (15, 3))
    others = [rng.normal(0.0, 2.0, (6, 3)) for _ in range(15)]
    w, mu, cov = fit_gmm(chosen, components=3, seed=1)
    lnk = np.concatenate([chosen[:, None], np.stack(others)], axis=1)
    lnk = _logpdf(lnk.reshape(-1, 3), mu, cov).reshape(15, 7, 3)
    for alpha in (1.0, 10.0):
        wc = fit_choice_weights(chosen, others, mu, cov, alpha=alpha)
        best = _choice_objective(np.log(wc), lnk, alpha)[0]
        for _ in range(20):  # no nearby weights do better
            assert _choice_objective(np.log(wc) + rng.normal(0, 0.05, 3), lnk, alpha)[0] <= best + 1e-9
    spread = [np.ptp(fit_choice_weights(chosen, others, mu, cov, alpha=al)) for al in (0.5, 10.0, 1000.0)]
    assert spread[0] > spread[1] > spread[2] and spread[2] < 0.01
    assert fit_choice_weights(chosen, [np.zeros((0, 3))] * 15, mu, cov) is None  # no rivals, no choice model


def test_version_1_prior_loads_and_version_2_round_trips_the_tables():
    v1 = ObjectPrior()
    for _ in range(4):
        v1.learn(RED, 70.0)
    old = json.dumps({"version": 1, "components": 3, "samples": v1.samples})
    loaded = ObjectPrior.from_json(old, where="t")
    feats = np.stack([features(RED, 70.0), features(BLUE, 200.0)])
    assert loaded.others == [[], [], [], []] and np.allclose(loaded.probabilities(feats), v1.probabilities(feats))
    p = ObjectPrior()
    _biased_stream(p, trials=12, seed=1, with_tables=True)
    again = ObjectPrior.from_json(p.to_json(), where="t")
    assert again.others == p.others and all(len(o) == 9 for o in again.others)
    assert np.allclose(again.probabilities(feats), p.probabilities(feats))


def test_stored_tables_are_bounded_and_non_finite_rivals_dropped():
    p = ObjectPrior(max_samples=5)
    rivals = [((0.0, 0.0), 50.0 + i) for i in range(40)] + [((float("nan"), 0.0), 60.0)]
    for _ in range(8):
        p.learn(RED, 80.0, others=rivals)
    assert len(p.samples) == len(p.others) == 5
    assert all(len(o) == 24 and np.all(np.isfinite(o)) for o in p.others)


def test_corrupt_stored_tables_are_reported_and_reset_without_touching_others(tmp_path):
    store = Store(tmp_path / "g.sqlite")
    try:
        good = ObjectPrior()
        good.learn(RED, 100.0, others=[(BLUE, 120.0)])
        store.set_child_param("C001", PRIOR_KEY, good.to_json())
        bad = json.loads(good.to_json())
        bad["others"] = [[[1.0, 2.0]]]  # pairs, not triples
        store.set_child_param("C002", PRIOR_KEY, json.dumps(bad))
        book = PriorBook(store)
        assert book.get("C002").samples == [] and any("C002" in m and "others" in m for m in book.problems)
        assert json.loads(store.get_child_param("C001", PRIOR_KEY))["others"] == good.others
        book.learn("C001", BLUE, 120.0, others=[(RED, 100.0)])
        stored = json.loads(store.get_child_param("C001", PRIOR_KEY))
        assert len(stored["samples"]) == len(stored["others"]) == 2
    finally:
        store.close()


def test_a_stray_pick_does_not_drag_its_components_mean(monkeypatch):
    """Two tight colour clusters of 7 picks and one stray 4.5 units (scaled) from the second: plain EM
    moves that component's mean by ~stray / 8 (0.57); the robust (Student-t-weighted) means about a
    third less (0.37: with the variance floor the stray is ~2.5 sd away, its weight about half a
    clean pick's), and on the clean clusters both agree."""
    import gazetable.service.attention.prior as P

    rng = np.random.default_rng(4)
    a = np.array([-2.0, 5.0, 19.0]) + rng.normal(0, 0.3, (7, 3))
    b = np.array([5.0, -2.0, 23.0]) + rng.normal(0, 0.3, (7, 3))
    stray = np.array([[5.0 - 4.5, -2.0, 23.0]])

    def mean_near_b(xs: np.ndarray) -> np.ndarray:
        _, mu, _ = fit_gmm(xs, components=2, seed=1)
        return mu[np.argmin(np.sum((mu - b.mean(axis=0)) ** 2, axis=1))]

    shift, clean = {}, {}
    for name, nu in (("robust", P._T_NU), ("plain", 1e12)):  # 1e12: every weight 1, plain EM
        monkeypatch.setattr(P, "_T_NU", nu)
        clean[name] = mean_near_b(np.vstack([a, b]))
        shift[name] = float(np.linalg.norm(mean_near_b(np.vstack([a, b, stray])) - clean[name]))
    assert shift["plain"] > 0.4  # the second component takes the stray
    assert shift["robust"] < 0.75 * shift["plain"]
    assert np.linalg.norm(clean["robust"] - clean["plain"]) < 0.1
