"""Seed 001's trial protocol (Section 4.2, Fig. 5) on the observation-level twin.

Ten objects about 10 cm apart about 0.5 m from the eyes; the simulated child's hidden preference
is a fixed 3-component mixture over (UV colour, log size), and each trial's layout is redrawn
until no object has a choice probability above 0.5. The child looks at the chosen object (noisy
ray from the twin); the system guesses objects in order of its score until it hits; attempts =
rank of the true object. After each trial the found object is a confirmed fixation, the only
thing the learned prior learns from. Methods: random, gaze only, gaze + learned prior, and the
Bayes ceiling (true preference and true noise model). Paper: about 4 attempts with gaze only vs
about 2 after 20 trials with the learned prior.

Noise levels: seed 002's Table II, and the project's own measured error when a measured table
is given with --own-noise (JSON of drivers.twin.observation.NoiseModel.from_json); without
one the "own" level is seed 002 x 0.6 and says so (no measured gaze error exists yet).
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
from gazetable.service.attention.prior import ObjectPrior, features  # noqa: E402

# the hidden preference: (U, V, log size) means and sds of three components, with weights
PREF_W = np.array([0.5, 0.3, 0.2])
PREF_MU = np.array([[-0.10, 0.25, np.log(70.0)], [0.25, -0.10, np.log(200.0)], [-0.15, -0.15, np.log(120.0)]])
PREF_SD = np.array([[0.05, 0.05, 0.2], [0.05, 0.05, 0.2], [0.05, 0.05, 0.2]])
PALETTE_UV = np.array([[-0.10, 0.25], [0.25, -0.10], [-0.15, -0.15], [0.0, 0.0], [0.15, 0.15],
                       [-0.25, 0.05], [0.05, -0.25], [0.2, 0.25]])


def pref_density(uv: np.ndarray, size_mm: np.ndarray) -> np.ndarray:
    x = np.c_[uv, np.log(size_mm)]
    z = (x[:, None, :] - PREF_MU[None]) / PREF_SD[None]
    return (PREF_W * np.exp(-0.5 * (z ** 2).sum(-1)) / PREF_SD.prod(axis=1)).sum(axis=1) + 1e-12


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


def run_level(noise: NoiseModel, *, rig_path: str | None, sequences: int, trials: int, seed: int
              ) -> dict[str, np.ndarray]:
    rig = load_rig(rig_path) if rig_path else default_rig()
    twin = ObservationTwin(rig, seed=seed, noise=noise)
    rng = np.random.default_rng(seed + 1000)
    truth_model = GazeErrorModel(noise.yaw_deg, noise.mae_h_deg, noise.mae_v_deg, noise.sigma_per_mae)
    att = {k: np.zeros((sequences, trials), dtype=np.int32) for k in ("random", "gaze", "prior", "ceiling")}
    for s in range(sequences):
        prior = ObjectPrior(components=3)
        for t in range(trials):
            uv, size, p = draw_layout(rng, 10)
            objs = twin.layout(10, sizes_mm=size, uvs=uv)
            centres = np.array([o.centroid_mm for o in objs])
            radii = size * 0.5
            truth = int(rng.choice(10, p=p))
            ray = twin.gaze_at(centres[truth], 0)
            sh, sv = (float(v) for v in truth_model.sigma_deg(ray.head_yaw_deg))
            lik = gaze_likelihood(np.array(ray.origin_mm), np.array(ray.direction), centres, radii,
                                  sigma_h_deg=sh, sigma_v_deg=sv)
            feats = np.array([features(tuple(uv[i]), float(size[i] * np.sqrt(3))) for i in range(10)])
            att["random"][s, t] = rank_of(rng.uniform(size=10), truth, rng)
            att["gaze"][s, t] = rank_of(lik, truth, rng)
            att["prior"][s, t] = rank_of(lik * prior.probabilities(feats), truth, rng)
            att["ceiling"][s, t] = rank_of(lik * p, truth, rng)
            prior.learn(tuple(uv[truth]), float(size[truth] * np.sqrt(3)))  # the found object, confirmed
    return att


def ci95(x: np.ndarray) -> tuple[float, float]:
    m = float(x.mean())
    h = 1.96 * float(x.std(ddof=1)) / np.sqrt(x.size) if x.size > 1 else 0.0
    return m, h


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="200 sequences (< 60 s)")
    ap.add_argument("--sequences", type=int, default=2000)
    ap.add_argument("--trials", type=int, default=20)
    ap.add_argument("--scenario", default="seed001_trials", help="only seed001_trials exists")
    ap.add_argument("--rig", default=None)
    ap.add_argument("--seed", type=int, default=None, help="one seed; default seeds 0-4 share the sequences")
    ap.add_argument("--own-noise", default=None, help="measured gaze error JSON for the '_own' level")
    a = ap.parse_args()
    if a.scenario != "seed001_trials":
        raise SystemExit(f"--scenario {a.scenario!r}: only 'seed001_trials' is defined")
    seqs = 200 if a.quick else a.sequences
    seed002 = NoiseModel()
    if a.own_noise:
        own = NoiseModel.from_json(a.own_noise)
    else:
        own = NoiseModel(mae_h_deg=tuple(0.6 * v for v in seed002.mae_h_deg),
                         mae_v_deg=tuple(0.6 * v for v in seed002.mae_v_deg), name="own-assumed(0.6 x seed002)")
        print("note: no measured gaze error given (--own-noise); '_own' uses seed002 x 0.6")
    out: dict[str, float] = {}
    ratios = []
    for suffix, noise in (("seed002", seed002), ("own", own)):
        t0 = time.perf_counter()
        seeds = [a.seed] if a.seed is not None else [0, 1, 2, 3, 4]
        parts = [run_level(noise, rig_path=a.rig, sequences=seqs // len(seeds), trials=a.trials, seed=sd)
                 for sd in seeds]
        att = {k: np.concatenate([p[k] for p in parts]) for k in parts[0]}
        dt = time.perf_counter() - t0
        print(f"== noise {noise.name}: {len(att['gaze'])} sequences x {a.trials} trials (seeds {seeds}) in {dt:.1f} s")
        for k in ("random", "gaze", "prior", "ceiling"):
            m1, h1 = ci95(att[k][:, 0].astype(float))
            m20, h20 = ci95(att[k][:, -1].astype(float))
            ft, fth = ci95((att[k][:, -1] == 1).astype(float))
            print(f"  {k:8s} attempts trial1 {m1:.2f}+-{h1:.2f}  trial{a.trials} {m20:.2f}+-{h20:.2f}"
                  f"  first-try@{a.trials} {ft:.3f}+-{fth:.3f}")
        ft_prior = float((att["prior"][:, -1] == 1).mean())
        ft_ceil = float((att["ceiling"][:, -1] == 1).mean())
        ratio = ft_prior / max(ft_ceil, 1e-9)
        ratios.append(ratio)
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
