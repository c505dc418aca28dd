"""Seed 001's trial protocol (Section 4.2, Fig. 5) on the observation-level twin.

Ten objects about 10 cm apart about 0.5 m from the eyes; the simulated child's hidden preference
is a fixed 3-component mixture over (UV colour, log size), and each trial's layout is redrawn
until no object has a choice probability above 0.5. The child looks at the chosen object (noisy
ray from the twin); the system guesses objects in order of its score until it hits; attempts =
rank of the true object. After each trial the found object is a confirmed fixation, the only
thing the learned prior learns from, together with the other nine objects of that table (the
prior fits its weights as a choice model). Methods: random, gaze only, gaze + learned prior, and the
Bayes ceiling (true preference and the twin's true sigma through the system's likelihood, which
models the object's extent as a spread of the aim point). Also in the same trials: the first
likelihood (a flat core as wide as the object) with the prior's power 0.5 that went with it. Printed beside: the learned prior learning from the chosen objects
alone (the third wave's learner, same trials: the baseline ratio), and the ceiling under the twin's
exact generative model (the twin aims at the centroid: no extent), a diagnostic. Paper: about 4
attempts with gaze only vs about 2 after 20 trials with the learned prior.

Noise levels: seed 002's Table II, and the project's own measured error: ``OWN_MEASURED`` below,
the calibrated per-fixation mean |horizontal| / |vertical| errors per head yaw that
``bench/gaze_accuracy.py --seed 0,1,2,3,4 --fps 2`` measured on 2026-12-14 (docs/BENCHMARKS.md "Perception",
"Perception" figures, 4.62 deg at yaw 0-30); ``--own-noise FILE`` (JSON of NoiseModel.from_json)
replaces it with a newer measurement. Both arms that use gaze take their likelihood from the system's error model for the
level being run (seed 002's table, or the measured one); the ceiling uses the twin's true noise,
which is the same table here.
"""

from __future__ import annotations

import os

os.environ["DEPTHAI_PROTOCOL"] = "usb"
os.environ["DEPTHAI_TELEMETRY"] = "0"

import argparse  # noqa: E402
import json  # noqa: E402
import time  # noqa: E402

import numpy as np  # noqa: E402

from gazetable.core.rig import default_rig, load_rig  # noqa: E402
from gazetable.drivers.twin.observation import NoiseModel, ObservationTwin  # noqa: E402
from gazetable.service.attention.posterior import GazeErrorModel, gaze_likelihood  # noqa: E402
from gazetable.service.attention.prior import PRIOR_EXPONENT, ObjectPrior, features  # noqa: E402

# the hidden preference: (U, V, log size) means and sds of three components, with weights
PREF_W = np.array([0.5, 0.3, 0.2])
PREF_MU = np.array([[-0.10, 0.25, np.log(70.0)], [0.25, -0.10, np.log(200.0)], [-0.15, -0.15, np.log(120.0)]])
PREF_SD = np.array([[0.05, 0.05, 0.2], [0.05, 0.05, 0.2], [0.05, 0.05, 0.2]])
# bench/gaze_accuracy.py --seed 0,1,2,3,4 --fps 2 of 2026-12-14 (third wave, docs/BENCHMARKS.md "Perception": calibrated,
# per fixation, mean |h| / |v| per yaw; 3D mean 3.18 / 5.23 / 5.55 / 5.08 deg at yaw 0 / 15 / 30 / 45, 4.62 at
# yaw 0-30). The second wave's run (2026-12-13, 5.78 deg): h 1.92 / 3.89 / 3.74 / 3.24, v 3.56 / 3.33 / 4.84 / 6.45.
OWN_MEASURED = NoiseModel(yaw_deg=(0.0, 15.0, 30.0, 45.0), mae_h_deg=(1.94, 3.84, 3.36, 3.06),
                          mae_v_deg=(2.35, 2.55, 2.88, 3.44), name="own-measured(gaze_accuracy 2026-12-14)")
PALETTE_UV = np.array([[-0.10, 0.25], [0.25, -0.10], [-0.15, -0.15], [0.0, 0.0], [0.15, 0.15],
                       [-0.25, 0.05], [0.05, -0.25], [0.2, 0.25]])


def pref_density(uv: np.ndarray, size_mm: np.ndarray) -> np.ndarray:
    x = np.c_[uv, np.log(size_mm)]
    z = (x[:, None, :] - PREF_MU[None]) / PREF_SD[None]
    return (PREF_W * np.exp(-0.5 * (z ** 2).sum(-1)) / PREF_SD.prod(axis=1)).sum(axis=1) + 1e-12


# prior_chosen: the same prior learning from the chosen objects alone (EM weights; the third wave's
# learner), the baseline; ceiling_exact: the true preference x the twin's exact generative model (aim
# at the centroid, Gaussian yaw / pitch offsets: no object extent), a diagnostic beside the ceiling
# gaze_flat / prior_flat / ceiling_flat: the same arms with the first likelihood (the flat core of
# the object's extent, posterior.gaze_likelihood(aim_spread=None)) and the prior's power 0.5 that
# went with it (until 2026-12-20): the baseline of the likelihood change, in the same trials
ARMS = ("random", "gaze", "prior", "prior_chosen", "ceiling", "ceiling_exact", "gaze_flat", "prior_flat",
        "ceiling_flat")
FLAT_EXPONENT = 0.5


def draw_layout(rng: np.random.Generator, n: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    while True:  # redraw until no object has choice probability above 0.5 (the condition)
        uv = PALETTE_UV[rng.integers(0, len(PALETTE_UV), n)] + rng.normal(0, 0.03, (n, 2))
        size = np.exp(rng.uniform(np.log(50.0), np.log(260.0), n))
        p = pref_density(uv, size)
        p /= p.sum()
        if p.max() <= 0.5:
            return uv, size, p


def rank_of(scores: np.ndarray, truth: int, rng: np.random.Generator) -> int:
    """Attempts: 1 + objects scored above the truth (ties broken at random)."""
    s = scores + rng.uniform(0, 1e-12, scores.shape)
    return int(1 + np.sum(s > s[truth]))


def run_level(noise: NoiseModel, *, system_model: GazeErrorModel, rig_path: str | None, sequences: int,
              trials: int, seed: int, prior_exponent: float = PRIOR_EXPONENT) -> dict[str, np.ndarray]:
    """Attempts per (sequence, trial) for each arm. ``system_model`` is the system's gaze error model
    (the gaze and prior arms' likelihood); the ceiling uses the twin's true ``noise``."""
    rig = load_rig(rig_path) if rig_path else default_rig()
    twin = ObservationTwin(rig, seed=seed, noise=noise)
    rng = np.random.default_rng(seed + 1000)
    ties = np.random.default_rng(seed + 2000)  # tie-breaks apart, so the layouts do not depend on the arms
    truth_model = GazeErrorModel(noise.yaw_deg, noise.mae_h_deg, noise.mae_v_deg, noise.sigma_per_mae)
    att = {k: np.zeros((sequences, trials), dtype=np.int32) for k in ARMS}
    for s in range(sequences):
        prior = ObjectPrior(components=3, exponent=prior_exponent)
        chosen_only = ObjectPrior(components=3, exponent=prior_exponent)
        for t in range(trials):
            uv, size, p = draw_layout(rng, 10)
            objs = twin.layout(10, sizes_mm=size, uvs=uv)
            centres = np.array([o.centroid_mm for o in objs])
            radii = size * 0.5
            truth = int(rng.choice(10, p=p))
            ray = twin.gaze_at(centres[truth], 0)
            o, d = np.array(ray.origin_mm), np.array(ray.direction)
            # per error model (the twin's truth, the system's): its likelihood and the flat-core baseline's
            (lik_true, flat_true), (lik_sys, flat_sys) = (
                [gaze_likelihood(o, d, centres, radii, sigma_h_deg=float(sh), sigma_v_deg=float(sv), aim_spread=spread)
                 for spread in (m.aim_spread, None)]
                for m in (truth_model, system_model) for sh, sv in [m.sigma_deg(ray.head_yaw_deg)])
            feats = np.array([features(tuple(uv[i]), float(size[i] * np.sqrt(3))) for i in range(10)])
            sh, sv = truth_model.sigma_deg(ray.head_yaw_deg)
            to = centres - o
            dyaw = np.degrees(np.angle(np.exp(1j * (np.arctan2(d[1], d[0]) - np.arctan2(to[:, 1], to[:, 0])))))
            dpit = np.degrees(np.arcsin(np.clip(d[2], -1, 1)) - np.arcsin(to[:, 2] / np.linalg.norm(to, axis=1)))
            lik_exact = np.exp(-0.5 * ((dyaw / sh) ** 2 + (dpit / sv) ** 2))
            att["random"][s, t] = rank_of(rng.uniform(size=10), truth, ties)
            att["gaze"][s, t] = rank_of(lik_sys, truth, ties)
            att["prior"][s, t] = rank_of(lik_sys * prior.probabilities(feats), truth, ties)
            att["prior_chosen"][s, t] = rank_of(lik_sys * chosen_only.probabilities(feats), truth, ties)
            att["ceiling"][s, t] = rank_of(lik_true * p, truth, ties)
            att["ceiling_exact"][s, t] = rank_of(lik_exact * p, truth, ties)
            att["gaze_flat"][s, t] = rank_of(flat_sys, truth, ties)
            att["prior_flat"][s, t] = rank_of(flat_sys * prior.probabilities(feats, exponent=FLAT_EXPONENT), truth, ties)
            att["ceiling_flat"][s, t] = rank_of(flat_true * p, truth, ties)
            # the found object, confirmed, with the rest of the table
            found = (tuple(uv[truth]), float(size[truth] * np.sqrt(3)))
            prior.learn(*found, others=[(tuple(uv[i]), float(size[i] * np.sqrt(3))) for i in range(10) if i != truth])
            chosen_only.learn(*found)
    return att


def ci95(x: np.ndarray) -> tuple[float, float]:
    m = float(x.mean())
    h = 1.96 * float(x.std(ddof=1)) / np.sqrt(x.size) if x.size > 1 else 0.0
    return m, h


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true",
                    help="60 sequences (16 s here; 100 took 48 s with the earlier EM)")
    ap.add_argument("--sequences", type=int, default=2000)
    ap.add_argument("--trials", type=int, default=20)
    ap.add_argument("--scenario", default="seed001_trials", help="only seed001_trials exists")
    ap.add_argument("--rig", default=None)
    ap.add_argument("--seed", type=int, default=None, help="one seed; default seeds 0-4 share the sequences")
    ap.add_argument("--own-noise", default=None, help="a newer measured gaze error JSON for the '_own' level")
    ap.add_argument("--prior-exponent", type=float, default=PRIOR_EXPONENT,
                    help="power of the learned density in the posterior (1 = the plain mixture, the baseline)")
    a = ap.parse_args()
    if a.scenario != "seed001_trials":
        raise SystemExit(f"--scenario {a.scenario!r}: only 'seed001_trials' is defined")
    seqs = 60 if a.quick else a.sequences
    seed002 = NoiseModel()
    own = NoiseModel.from_json(a.own_noise) if a.own_noise else OWN_MEASURED
    print(f"'_own' level: {own.name}: yaw {own.yaw_deg}, MAE h {own.mae_h_deg}, v {own.mae_v_deg} deg")
    out: dict[str, float] = {}
    ratios = []
    # the system's error model per level: seed 002's table (the service default) or the measured one
    systems = {"seed002": GazeErrorModel(),
               "own": GazeErrorModel(own.yaw_deg, own.mae_h_deg, own.mae_v_deg, own.sigma_per_mae)}
    for suffix, noise in (("seed002", seed002), ("own", own)):
        t0, c0 = time.perf_counter(), time.process_time()
        seeds = [a.seed] if a.seed is not None else [0, 1, 2, 3, 4]
        parts = [run_level(noise, system_model=systems[suffix], rig_path=a.rig, sequences=seqs // len(seeds),
                           trials=a.trials, seed=sd, prior_exponent=a.prior_exponent) for sd in seeds]
        att = {k: np.concatenate([p[k] for p in parts]) for k in parts[0]}
        dt, dc = time.perf_counter() - t0, time.process_time() - c0
        print(f"== noise {noise.name}: {len(att['gaze'])} sequences x {a.trials} trials (seeds {seeds}) in"
              f" {dt:.1f} s wall, {dc:.1f} s CPU (load {os.getloadavg()[0]:.1f})")
        for k in ARMS:
            m1, h1 = ci95(att[k][:, 0].astype(float))
            m20, h20 = ci95(att[k][:, -1].astype(float))
            ft, fth = ci95((att[k][:, -1] == 1).astype(float))
            print(f"  {k:11s} attempts trial1 {m1:.2f}+-{h1:.2f}  trial{a.trials} {m20:.2f}+-{h20:.2f}"
                  f"  first-try@{a.trials} {ft:.3f}+-{fth:.3f}")
        ft_prior = float((att["prior"][:, -1] == 1).mean())
        ft_ceil = float((att["ceiling"][:, -1] == 1).mean())
        ratio = ft_prior / max(ft_ceil, 1e-9)
        ratios.append(ratio)
        ft_base = float((att["prior_chosen"][:, -1] == 1).mean())
        ft_exact = float((att["ceiling_exact"][:, -1] == 1).mean())
        print(f"  learned prior (choice-model weights, exponent {a.prior_exponent:g}): first try {ft_prior:.3f} vs"
              f" learning from the chosen objects alone (same trials) {ft_base:.3f}: ratio to the baseline"
              f" {ft_prior / max(ft_base, 1e-9):.3f}; to the ceiling {ratio:.3f} vs {ft_base / max(ft_ceil, 1e-9):.3f}")
        late = slice(max(0, a.trials - 5), a.trials)  # trials 16-20: five times the trials, a steadier figure
        ft_late = {k: float((att[k][:, late] == 1).mean()) for k in ("prior", "prior_chosen", "ceiling")}
        print(f"  first try over trials {late.start + 1}-{a.trials}: prior {ft_late['prior']:.3f}, chosen objects"
              f" alone {ft_late['prior_chosen']:.3f}, ceiling {ft_late['ceiling']:.3f}: ratio"
              f" {ft_late['prior'] / max(ft_late['ceiling'], 1e-9):.3f} vs {ft_late['prior_chosen'] / max(ft_late['ceiling'], 1e-9):.3f}")
        print(f"  ceiling with the twin's exact generative model (no object extent) {ft_exact:.3f}: the learned"
              f" prior reaches {ft_prior / max(ft_exact, 1e-9):.3f} of it (the system's likelihood keeps the extent)")
        ft_flat = {k: float((att[k][:, -1] == 1).mean()) for k in ("gaze_flat", "prior_flat", "ceiling_flat")}
        ft_gaze = float((att["gaze"][:, -1] == 1).mean())
        print(f"  baseline, the flat-core likelihood (prior power {FLAT_EXPONENT:g}), same trials: first try gaze only"
              f" {ft_flat['gaze_flat']:.3f} (now {ft_gaze:.3f}, ratio {ft_gaze / max(ft_flat['gaze_flat'], 1e-9):.3f}),"
              f" learned prior {ft_flat['prior_flat']:.3f} (now {ft_prior:.3f}, ratio"
              f" {ft_prior / max(ft_flat['prior_flat'], 1e-9):.3f}), ceiling {ft_flat['ceiling_flat']:.3f}; its ratio"
              f" to its ceiling {ft_flat['prior_flat'] / max(ft_flat['ceiling_flat'], 1e-9):.3f}")
        print(f"  paper (seed 001 Fig. 5): ~4 attempts gaze only, ~2 after 20 trials with the prior;"
              f" ratio prior/ceiling first-try = {ratio:.3f} (baseline random first-try"
              f" {(att['random'][:, -1] == 1).mean():.3f})")
        out[f"attempts_gaze_trial20_{suffix}"] = round(float(att["gaze"][:, -1].mean()), 3)
        out[f"attempts_prior_trial20_{suffix}"] = round(float(att["prior"][:, -1].mean()), 3)
        out[f"first_try_prior_trial20_{suffix}"] = round(ft_prior, 4)
        out[f"first_try_ceiling_{suffix}"] = round(ft_ceil, 4)
    out["ratio_to_ceiling"] = round(min(ratios), 4)
    print(json.dumps(out))


if __name__ == "__main__":
    main()
