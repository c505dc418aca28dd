"""The target posterior of seed 001 Eqs. (2)-(5) and the gaze error model (seed 002 Table II).

P(target | gaze, saliency, S) is proportional to the gaze likelihood (the density of the ray's
angular offset from the target, Gaussian with a sigma that grows with head yaw) x bottom-up
saliency x the learned prior P(target | S). "elsewhere" has a flat likelihood equal to the
Gaussian's density at ``elsewhere_sigmas`` sigmas, so a ray far from every target goes there.

The target's extent: the child's aim point is spread over the target around its centre, per
axis with a sd of ``aim_spread`` x its angular radius (0.5: a uniform disc's), which adds to the
gaze error's variance. The likelihood is then a density for every target, so a large object
does not draw the rays of its neighbours (docs/decisions.md).
"""

from __future__ import annotations

import logging
import math
from dataclasses import dataclass

import numpy as np

from gazetable.core.geometry import normalize
from gazetable.core.types import ELSEWHERE, AttentionEstimate, GazeRay

logger = logging.getLogger(__name__)

# seed 002 Table II: mean absolute gaze error (deg) at head yaw 0 / 15 / 30
SEED002_YAW_DEG = (0.0, 15.0, 30.0)
SEED002_MAE_H_DEG = (4.21, 5.49, 8.28)
SEED002_MAE_V_DEG = (5.90, 8.72, 13.48)


@dataclass(frozen=True, slots=True)
class GazeErrorModel:
    """Gaussian gaze error with sigma = ``sigma_per_mae`` x the MAE interpolated by head yaw."""

    yaw_deg: tuple[float, ...] = SEED002_YAW_DEG
    mae_h_deg: tuple[float, ...] = SEED002_MAE_H_DEG
    mae_v_deg: tuple[float, ...] = SEED002_MAE_V_DEG
    sigma_per_mae: float = 1.25
    aim_spread: float | None = 0.5  # aim point's sd / the target's angular radius; None: the flat core

    def sigma_deg(self, head_yaw_deg: float | np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(sigma_h, sigma_v) in degrees; linear interpolation, linear extrapolation beyond."""
        y = np.abs(np.asarray(head_yaw_deg, dtype=np.float64))
        y = np.nan_to_num(y, nan=float(self.yaw_deg[-1]))
        return (self.sigma_per_mae * _lin(y, self.yaw_deg, self.mae_h_deg),
                self.sigma_per_mae * _lin(y, self.yaw_deg, self.mae_v_deg))


def _lin(x: np.ndarray, xs: tuple[float, ...], ys: tuple[float, ...]) -> np.ndarray:
    xs_a, ys_a = np.asarray(xs), np.asarray(ys)
    slope = (ys_a[-1] - ys_a[-2]) / (xs_a[-1] - xs_a[-2])
    return np.where(x <= xs_a[-1], np.interp(x, xs_a, ys_a), ys_a[-1] + slope * (x - xs_a[-1]))


@dataclass(frozen=True, slots=True)
class TargetSet:
    """Targets as arrays: ids, centres (N, 3) mm, radii (N,) mm, saliency (N,), prior (N,)."""

    ids: tuple[str, ...]
    centres_mm: np.ndarray
    radii_mm: np.ndarray
    saliency: np.ndarray
    prior: np.ndarray


def gaze_likelihood(origin_mm: np.ndarray, direction: np.ndarray, centres_mm: np.ndarray, radii_mm: np.ndarray,
                    *, sigma_h_deg: float, sigma_v_deg: float, aim_spread: float | None = 0.5) -> np.ndarray:
    """Density of the observed ray given each target (N,): horizontal / vertical angular offsets
    from the target's centre under independent Gaussians whose variances add (``aim_spread`` x the
    target's angular radius)^2 (the module doc). ``aim_spread`` None: the offsets beyond the
    angular radius under the gaze error alone (the flat-core model, kept as a baseline)."""
    d = normalize(np.asarray(direction, dtype=np.float64).reshape(3))
    to = np.asarray(centres_mm, dtype=np.float64).reshape(-1, 3) - np.asarray(origin_mm, dtype=np.float64).reshape(3)
    dist = np.linalg.norm(to, axis=1)
    t = normalize(to)
    yaw_r, pit_r = math.atan2(d[1], d[0]), math.asin(max(-1.0, min(1.0, d[2])))
    yaw_t, pit_t = np.arctan2(t[:, 1], t[:, 0]), np.arcsin(np.clip(t[:, 2], -1, 1))
    dyaw = np.degrees(np.angle(np.exp(1j * (yaw_t - yaw_r)))) * math.cos(pit_r)  # on-sphere horizontal offset
    dpit = np.degrees(pit_t - pit_r)
    ang_r = np.degrees(np.arctan2(np.asarray(radii_mm, dtype=np.float64), np.maximum(dist, 1.0)))
    if aim_spread is None:
        tot = np.hypot(dyaw, dpit)
        shrink = np.where(tot > 0, np.maximum(tot - ang_r, 0.0) / np.maximum(tot, 1e-9), 0.0)
        ex, ey = dyaw * shrink / sigma_h_deg, dpit * shrink / sigma_v_deg
        lik = np.exp(-0.5 * (ex * ex + ey * ey)) / (2 * math.pi * sigma_h_deg * sigma_v_deg)
    else:
        spread2 = (aim_spread * ang_r) ** 2
        vh, vv = sigma_h_deg ** 2 + spread2, sigma_v_deg ** 2 + spread2
        lik = np.exp(-0.5 * (dyaw * dyaw / vh + dpit * dpit / vv)) / (2 * math.pi * np.sqrt(vh * vv))
    lik[(dist < 1.0) | ~np.isfinite(lik)] = 0.0
    return lik


def posterior(ray: GazeRay | None, targets: TargetSet, *, model: GazeErrorModel = GazeErrorModel(),
              elsewhere_sigmas: float = 3.0, elsewhere_prior: float = 0.05, use_prior: bool = True,
              use_saliency: bool = True, t_ns: int | None = None) -> AttentionEstimate:
    """Seed 001 Eq. (3) over the targets plus "elsewhere"; never raises on bad input.

    ``t_ns`` stamps the estimate (default: the ray's time); without a ray it is the frame's time.
    """
    t_ns = t_ns if t_ns is not None else (ray.t_ns if ray is not None else 0)
    sensor = ray.sensor_id if ray is not None else ""
    conf = float(ray.confidence) if ray is not None and math.isfinite(ray.confidence) else 0.0
    # bad input: "elsewhere", and the estimate's confidence (gaze_confidence) says it is not to be trusted
    fallback = AttentionEstimate(t_ns, {ELSEWHERE: 1.0}, ELSEWHERE, 1.0, sensor, 0.0)
    if ray is None or ray.source == "none" or not targets.ids:
        return fallback
    o, d = np.asarray(ray.origin_mm, dtype=np.float64), np.asarray(ray.direction, dtype=np.float64)
    if not (np.all(np.isfinite(o)) and np.all(np.isfinite(d))) or np.linalg.norm(d) < 1e-6:
        return fallback
    to_targets = targets.centres_mm - o
    if np.all(to_targets @ d <= 0):  # pointing away from every target (and the table)
        return fallback
    sh, sv = (float(s) for s in model.sigma_deg(ray.head_yaw_deg))
    lik = gaze_likelihood(o, d, targets.centres_mm, targets.radii_mm, sigma_h_deg=sh, sigma_v_deg=sv,
                          aim_spread=model.aim_spread)
    # a ray from inside a target (e.g. the head) says nothing about it
    inside = np.linalg.norm(targets.centres_mm - o, axis=1) < targets.radii_mm
    lik[inside] = 0.0
    score = lik.copy()
    if use_saliency:
        sal = np.nan_to_num(np.asarray(targets.saliency, dtype=np.float64), nan=0.0)
        score *= np.maximum(sal, 1e-3) / max(float(sal.mean()), 1e-6)
    if use_prior:
        pr = np.nan_to_num(np.asarray(targets.prior, dtype=np.float64), nan=0.0)
        score *= pr * len(pr) / max(float(pr.sum()), 1e-12)
    score *= 1.0 - elsewhere_prior
    flat = math.exp(-0.5 * elsewhere_sigmas ** 2) / (2 * math.pi * sh * sv)
    else_score = elsewhere_prior * flat * len(targets.ids)
    total = float(score.sum()) + else_score
    if not math.isfinite(total) or total <= 0:
        return fallback
    post = {tid: float(s / total) for tid, s in zip(targets.ids, score)}
    post[ELSEWHERE] = else_score / total
    best = max(post, key=post.__getitem__)
    return AttentionEstimate(t_ns, post, best, post[best], sensor, conf)
