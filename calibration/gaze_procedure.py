"""Per-child gaze calibration: targets one by one, fixation detection, the Eq. (2) fit, comparison.

For each target (9 by default) the wizard records the child's eye features while the target is
shown. A fixation is a run of at least ``min_fixation_s`` (0.5 s) where the (median-smoothed,
uncalibrated) gaze angle stays within ``max_dispersion_deg``; only those samples are labelled
with the true direction from the eye to the target, in the head frame, and go to the
perception part's :func:`gazetable.calibration.gaze_model.fit_gaze_model` (Eq. 2, plus the 3D eye
model when the recording carries its inputs, as the gaze stage's features do).

:func:`simulate_recording` makes recordings of a known child (Eq. (2) inverted, with feature
noise, outliers, or a child who never fixates) for the twin, tests and benchmarks.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass, field

import numpy as np
from numpy.lib.stride_tricks import sliding_window_view
from scipy.ndimage import median_filter

from gazetable.calibration.errors import CalibrationError
from gazetable.calibration.gaze_model import (DEFAULT_PARAMS, GazeModelError, GazeModelParams, GazeSample,
                                              angles_from_head_direction, fit_gaze_model, predict_angles_deg)
from gazetable.core.rig import Rig

logger = logging.getLogger(__name__)

EYES = ("left", "right")
MIN_TARGETS = 5


@dataclass(frozen=True, slots=True)
class TargetRecording:
    """What was recorded while one target was shown (N frames; eyes ordered left, right).

    ``R_table_head`` maps head-frame directions (x forward, y child's left, z up) into the table
    frame; ``eye_mm`` is the gaze origin in the table frame (from the head pose). ``anchor_head_mm``
    and ``ray_head`` are the 3D eye model's inputs per eye (``EyeFeature`` of the perception
    part; NaN when not seen): without them the fit is Eq. (2) alone.
    """

    target_id: str
    target_mm: np.ndarray        # (3,)
    t_ns: np.ndarray             # (N,) int64
    h: np.ndarray                # (N, 2) Eq. (2) features per eye, NaN when not seen
    v: np.ndarray                # (N, 2)
    eye_mm: np.ndarray           # (N, 3)
    R_table_head: np.ndarray     # (N, 3, 3)
    anchor_head_mm: np.ndarray | None = None  # (N, 2, 3)
    ray_head: np.ndarray | None = None        # (N, 2, 3)


@dataclass(slots=True)
class GazeCalibration:
    params: GazeModelParams
    residual_deg: float
    fixated: list[str]
    missed: list[str]
    samples: list[GazeSample] = field(default_factory=list)


def default_gaze_targets(rig: Rig) -> dict[str, np.ndarray]:
    """Nine targets: eight points on the table top around the centre and the robot's head."""
    xs, ys = (-250.0, 0.0, 250.0), (-250.0, 0.0, 250.0)
    pts = {f"table_{i}{j}": np.array([x, y, 0.0]) for i, x in enumerate(xs) for j, y in enumerate(ys)}
    pts.pop("table_22")
    robot = rig.targets.get("robot")
    pts["robot"] = np.asarray(robot.position_mm, dtype=float) if robot else np.array([650.0, 0.0, 350.0])
    return pts


def fixation_mask(t_ns: np.ndarray, theta_deg: np.ndarray, delta_deg: np.ndarray, *, min_fixation_s: float = 0.5,
                  max_dispersion_deg: float = 9.0, smooth_s: float = 0.25) -> np.ndarray:
    """Samples that belong to the longest stable-gaze run lasting >= ``min_fixation_s``.

    Uncalibrated per-frame angles are noisy (1 px of iris noise is ~5 deg), so they are median
    filtered over ``smooth_s`` first; the dispersion is the 5-95 % spread within each window.
    """
    n = t_ns.shape[0]
    if n < 3:
        return np.zeros(n, dtype=bool)
    dt_s = float(np.median(np.diff(t_ns))) * 1e-9
    if dt_s <= 0:
        raise CalibrationError("gaze samples: timestamps do not increase", todo="record with a monotonic clock")
    win = max(int(np.ceil(min_fixation_s / dt_s)) + 1, 2)
    ok = np.isfinite(theta_deg) & np.isfinite(delta_deg)
    if n < win:
        return np.zeros(n, dtype=bool)
    smooth = max(int(round(smooth_s / dt_s)) | 1, 3)
    th = median_filter(np.where(ok, theta_deg, 0.0), size=smooth, mode="nearest")
    de = median_filter(np.where(ok, delta_deg, 0.0), size=smooth, mode="nearest")
    wt, wd, wk = sliding_window_view(th, win), sliding_window_view(de, win), sliding_window_view(ok, win)
    spread_t = np.diff(np.percentile(wt, [5, 95], axis=1), axis=0)[0]
    spread_d = np.diff(np.percentile(wd, [5, 95], axis=1), axis=0)[0]
    disp = np.maximum(spread_t, spread_d)
    steady = (disp <= max_dispersion_deg) & wk.all(axis=1)
    if not steady.any():
        return np.zeros(n, dtype=bool)
    # Longest run of steady window starts; its windows' union is the fixation.
    edges = np.diff(np.r_[0, steady.astype(np.int8), 0])
    starts, ends = np.flatnonzero(edges == 1), np.flatnonzero(edges == -1)
    k = int(np.argmax(ends - starts))
    mask = np.zeros(n, dtype=bool)
    mask[starts[k]:ends[k] - 1 + win] = True
    # The percentile spread tolerates a few samples of the saccade at the run's edges: drop
    # samples far from the fixation's median so they are not labelled with this target.
    far = (np.abs(th - np.median(th[mask])) > max_dispersion_deg / 2) | (np.abs(de - np.median(de[mask])) > max_dispersion_deg / 2)
    return mask & ~far & ok


def samples_for_target(rec: TargetRecording, *, min_fixation_s: float = 0.5,
                       max_dispersion_deg: float = 9.0) -> list[GazeSample]:
    """Labelled samples of one target ([] when the child did not fixate it)."""
    n = rec.t_ns.shape[0]
    if rec.h.shape != (n, 2) or rec.v.shape != (n, 2) or rec.eye_mm.shape != (n, 3) or rec.R_table_head.shape != (n, 3, 3):
        raise CalibrationError(f"target {rec.target_id}: recording arrays disagree in shape", todo="record again")
    geo = rec.anchor_head_mm is not None and rec.ray_head is not None
    if geo and (np.shape(rec.anchor_head_mm) != (n, 2, 3) or np.shape(rec.ray_head) != (n, 2, 3)):
        raise CalibrationError(f"target {rec.target_id}: 3D eye arrays are not (N, 2, 3)", todo="record again")
    # Fixation test on the mean of the eyes' uncalibrated angles (one eye may be lost for a while).
    angs = [predict_angles_deg(DEFAULT_PARAMS, rec.h[:, k], rec.v[:, k], eye) for k, eye in enumerate(EYES)]
    with np.errstate(all="ignore"):
        th = np.nanmean(np.stack([a[0] for a in angs]), axis=0) if n else np.zeros(0)
        de = np.nanmean(np.stack([a[1] for a in angs]), axis=0) if n else np.zeros(0)
    mask = fixation_mask(rec.t_ns, th, de, min_fixation_s=min_fixation_s, max_dispersion_deg=max_dispersion_deg)
    if not mask.any():
        return []
    to_target = np.asarray(rec.target_mm, dtype=float)[None] - rec.eye_mm[mask]
    d_head = np.einsum("nji,nj->ni", rec.R_table_head[mask], to_target)  # R^T d: table -> head frame
    t_true, d_true = angles_from_head_direction(d_head)
    # One sample per eye and target: the fixation's median features. Per-frame features carry
    # ~1 px of iris noise, which would bias the fitted gains low (errors in the regressor);
    # the median of a fixation's frames removes that noise and the blink/outlier frames.
    out = []
    for k, eye in enumerate(EYES):
        good = np.isfinite(rec.h[mask, k]) & np.isfinite(rec.v[mask, k])
        if good.sum() < 3:
            continue
        extra = _eye_geometry(rec, mask, good, k) if geo else {}
        out.append(GazeSample(float(np.median(rec.h[mask, k][good])), float(np.median(rec.v[mask, k][good])),
                              float(np.median(t_true[good])), float(np.median(d_true[good])), eye,  # type: ignore[arg-type]
                              float(good.sum()), **extra))
    return out


def _eye_geometry(rec: TargetRecording, mask: np.ndarray, good: np.ndarray, k: int) -> dict[str, tuple]:
    """The fixation's median 3D eye inputs of eye ``k`` (empty when a frame lacks them: the fit
    then falls back to Eq. (2) alone rather than mixing models)."""
    a = np.asarray(rec.anchor_head_mm, dtype=float)[mask, k][good]
    r = np.asarray(rec.ray_head, dtype=float)[mask, k][good]
    ok = np.all(np.isfinite(a), axis=1) & np.all(np.isfinite(r), axis=1)
    if ok.sum() < 3:
        return {}
    ray = np.median(r[ok], axis=0)
    ray = ray / max(float(np.linalg.norm(ray)), 1e-12)
    return {"anchor_head_mm": tuple(float(c) for c in np.median(a[ok], axis=0)),
            "ray_head": tuple(float(c) for c in ray)}


def calibrate_gaze(recordings: list[TargetRecording], *, child: str, min_targets: int = MIN_TARGETS,
                   min_fixation_s: float = 0.5) -> GazeCalibration:
    """Fixation samples of every target -> Eq. (2) parameters and their residual (deg).

    Raises:
        CalibrationError: fewer than ``min_targets`` targets were fixated, or the fit failed.
    """
    fixated, missed, samples = [], [], []
    for rec in recordings:
        s = samples_for_target(rec, min_fixation_s=min_fixation_s)
        (fixated if s else missed).append(rec.target_id)
        samples.extend(s)
    if len(fixated) < min_targets:
        raise CalibrationError(
            f"child {child}: fixated only {len(fixated)} of {len(recordings)} targets (missed {missed}); need "
            f"{min_targets}", todo="repeat the missed targets: point at each one, wait until the child looks at it "
                                   f"steadily for {min_fixation_s:.1f} s (a sound or the robot's LED helps)")
    try:
        params, residual = fit_gaze_model(samples)
    except GazeModelError as exc:
        raise CalibrationError(f"child {child}: gaze fit failed: {exc}",
                               todo="repeat the procedure with targets spread over the table and the robot") from None
    logger.info("child %s: gaze calibrated on %d targets (%d samples), residual %.2f deg", child, len(fixated),
                len(samples), residual)
    return GazeCalibration(params, residual, fixated, missed, samples)


def compare_fits(previous: GazeModelParams, new: GazeModelParams) -> float:
    """Mean angular difference (deg) between two fits' predictions over typical eye features."""
    h, v = np.meshgrid(np.linspace(-0.15, 0.15, 7), np.linspace(-0.1, 0.1, 5))
    diffs = []
    for eye in EYES:
        t0, d0 = predict_angles_deg(previous, h.ravel(), v.ravel(), eye)
        t1, d1 = predict_angles_deg(new, h.ravel(), v.ravel(), eye)
        diffs.append(np.hypot(t1 - t0, d1 - d0))
    return float(np.mean(np.concatenate(diffs)))


def features_from_angles(params: GazeModelParams, theta_deg: np.ndarray, delta_deg: np.ndarray,
                         *, eye: str) -> tuple[np.ndarray, np.ndarray]:
    """Eq. (2) inverted: the (h, v) that produce head-frame angles (theta, delta) for one eye."""
    sign = 1.0 if eye == "left" else -1.0
    th_temporal = sign * np.asarray(theta_deg, dtype=float)
    h = np.tan(np.radians(th_temporal)) / params.a0 + params.a1
    v = np.tan(np.radians(np.asarray(delta_deg, dtype=float))) / params.b0 + params.b1
    return h, v


def simulate_recording(target_id: str, target_mm: np.ndarray, *, params: GazeModelParams, eye_mm: np.ndarray,
                       rng: np.random.Generator, duration_s: float = 1.5, fps: float = 30.0,
                       latency_s: float = 0.3, noise_px: float = 1.0, L_px: float = 30.0,
                       outlier_frac: float = 0.0, fixates: bool = True, t0_ns: int = 0) -> TargetRecording:
    """One target's recording; ``fixates=False`` gives a child whose gaze keeps moving."""
    n = int(round(duration_s * fps))
    t_ns = t0_ns + (np.arange(n) * 1e9 / fps).astype(np.int64)
    R = np.eye(3)  # head frame = table axes (x forward toward the robot, y child's left, z up)
    d = np.asarray(target_mm, dtype=float) - np.asarray(eye_mm, dtype=float)
    th_t, de_t = angles_from_head_direction(d)
    t_s = (t_ns - t0_ns) * 1e-9
    if fixates:
        th = np.where(t_s < latency_s, 0.0, float(th_t))
        de = np.where(t_s < latency_s, -20.0, float(de_t))
    else:  # restless gaze, 60-140 deg/s: never 0.5 s within a few degrees
        th = 20.0 * np.sin(2 * np.pi * 1.1 * t_s + rng.uniform(0, 6.28))
        de = -15.0 + 12.0 * np.cos(2 * np.pi * 0.9 * t_s)
    h = np.zeros((n, 2))
    v = np.zeros((n, 2))
    for k, eye in enumerate(("left", "right")):
        hk, vk = features_from_angles(params, th, de, eye=eye)
        h[:, k] = hk + rng.normal(0.0, noise_px / L_px, n)
        v[:, k] = vk + rng.normal(0.0, noise_px / L_px, n)
    if outlier_frac > 0:
        bad = rng.random((n, 2)) < outlier_frac
        h[bad] += rng.normal(0.0, 0.15, int(bad.sum()))
        v[bad] += rng.normal(0.0, 0.15, int(bad.sum()))
    return TargetRecording(target_id, np.asarray(target_mm, dtype=float), t_ns, h, v,
                           np.repeat(np.asarray(eye_mm, dtype=float)[None], n, axis=0), np.repeat(R[None], n, axis=0))
