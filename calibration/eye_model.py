"""A geometric 3D eye model beside seed 002 Eq. (2): pupil ray against an eyeball sphere.

Per eye, the eyeball centre sits at a fixed offset (per child) from the eye's corner midpoint,
in the head frame (x forward, y the child's left, z up, mm). The pupil pixel's camera ray,
expressed in the head's orientation, meets the sphere of the pupil radius about that centre;
centre -> pupil is the optical axis, and a per-eye kappa (horizontal, vertical) turns it into
the visual axis. Unlike Eq. (2) this needs no corner-line normalisation, so it does not lose
gain when the eye is foreshortened at head yaw; it does need the corner midpoint in 3D (the
landmark corners' pixel at the head pose's depth), and it is only as good as the head's
orientation. On the twin it scored best averaged with Eq. (2) (see the README, "Perception").

Pure math, vectorised over samples; no I/O.
"""

from __future__ import annotations

import logging
import math
from dataclasses import dataclass

import numpy as np
from scipy.optimize import least_squares

logger = logging.getLogger(__name__)

# Anatomical defaults (head frame, relative to the corner midpoint): the centre of rotation lies
# ~9-10 mm behind the line through the canthi and ~1.5 mm above it; the entrance pupil is
# ~11.5 mm from it (a child's eye, axial length ~22-23 mm).
CENTRE_OFFSET_MM = (-9.5, 0.0, 1.5)
PUPIL_RADIUS_MM = 11.5
N_PARAMS = 11  # centre offset left (3), right (3), pupil radius, kappa left (h, v), right (h, v)
# Priors of the fit (standard deviations): they keep the 9-point fit from trading the centre
# offset against kappa, which are nearly interchangeable over a small range of gaze angles.
PRIOR_CENTRE_MM = 3.0
PRIOR_RADIUS_MM = 1.5
PRIOR_KAPPA_DEG = 4.0


class EyeModelError(ValueError):
    """Parameters or samples the eye model cannot use; the message names the field."""


@dataclass(frozen=True, slots=True)
class EyeModelParams:
    """Per-child eye geometry: centre offsets (mm, head frame), pupil radius, kappa (deg)."""

    centre_left_mm: tuple[float, float, float] = CENTRE_OFFSET_MM
    centre_right_mm: tuple[float, float, float] = CENTRE_OFFSET_MM
    pupil_radius_mm: float = PUPIL_RADIUS_MM
    kappa_left_deg: tuple[float, float] = (0.0, 0.0)
    kappa_right_deg: tuple[float, float] = (0.0, 0.0)

    def to_list(self) -> list[float]:
        return [*self.centre_left_mm, *self.centre_right_mm, self.pupil_radius_mm, *self.kappa_left_deg,
                *self.kappa_right_deg]

    @staticmethod
    def from_list(values: object, *, source: str = "eye3d") -> "EyeModelParams":
        """Parse the stored list of 11 numbers, naming the field when it is not usable."""
        if not isinstance(values, (list, tuple)) or len(values) != N_PARAMS:
            raise EyeModelError(f"{source}: expected a list of {N_PARAMS} numbers, got {values!r}")
        if any(isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(float(v))
               for v in values):
            raise EyeModelError(f"{source}: expected finite numbers, got {values!r}")
        x = [float(v) for v in values]
        if not 5.0 <= x[6] <= 20.0:
            raise EyeModelError(f"{source}[6] (pupil radius): expected 5..20 mm, got {x[6]}")
        return EyeModelParams((x[0], x[1], x[2]), (x[3], x[4], x[5]), x[6], (x[7], x[8]), (x[9], x[10]))


DEFAULT_EYE_MODEL = EyeModelParams()


def _forward(x: np.ndarray, anchor: np.ndarray, ray: np.ndarray, left: np.ndarray) -> np.ndarray:
    """Visual axes (N, 3) in the head frame for parameter vector ``x``."""
    centre = np.where(left[:, None], x[0:3], x[3:6])
    kappa = np.where(left[:, None], x[7:9], x[9:11])
    C = anchor + centre  # the camera centre is the origin of these head-oriented coordinates
    b = np.sum(ray * C, axis=1)
    disc = b * b - (np.sum(C * C, axis=1) - x[6] ** 2)
    # A pupil ray that misses the sphere (pixel noise) takes the point nearest to it.
    X = (b - np.sqrt(np.maximum(disc, 0.0)))[:, None] * ray
    o = X - C
    o = o / np.maximum(np.linalg.norm(o, axis=1, keepdims=True), 1e-9)
    # Kappa as the temporal angle per eye, so the same sign means the same anatomy in both eyes.
    sign = np.where(left, 1.0, -1.0)
    th = np.arctan2(o[:, 1], o[:, 0]) + np.radians(sign * kappa[:, 0])
    de = np.arctan2(o[:, 2], np.hypot(o[:, 0], o[:, 1])) + np.radians(kappa[:, 1])
    return np.stack([np.cos(de) * np.cos(th), np.cos(de) * np.sin(th), np.sin(de)], axis=1)


def _inputs(anchor_head_mm: np.ndarray, ray_head: np.ndarray, eye: np.ndarray) -> tuple[np.ndarray, ...]:
    a = np.asarray(anchor_head_mm, dtype=np.float64).reshape(-1, 3)
    r = np.asarray(ray_head, dtype=np.float64).reshape(-1, 3)
    if a.shape != r.shape:
        raise EyeModelError(f"anchor_head_mm {a.shape} and ray_head {r.shape} differ in shape")
    r = r / np.maximum(np.linalg.norm(r, axis=1, keepdims=True), 1e-12)
    e = np.asarray(eye).reshape(-1)
    if e.shape[0] != a.shape[0] or not np.all(np.isin(e, ("left", "right"))):
        raise EyeModelError(f"eye: expected one 'left'/'right' per sample, got {e[:4]!r}")
    return a, r, e == "left"


def visual_axes_head(params: EyeModelParams, anchor_head_mm: np.ndarray, ray_head: np.ndarray,
                     eye: np.ndarray) -> np.ndarray:
    """Unit visual axes (N, 3) in the head frame.

    ``anchor_head_mm`` (N, 3): the eye's corner midpoint relative to the camera centre, rotated
    into the head's orientation (R_cam_head^T p_cam); ``ray_head`` (N, 3): the pupil pixel's
    camera ray rotated the same way; ``eye``: 'left'/'right' per sample.
    """
    a, r, left = _inputs(anchor_head_mm, ray_head, eye)
    return _forward(np.array(params.to_list()), a, r, left)


def fit_eye_model(anchor_head_mm: np.ndarray, ray_head: np.ndarray, eye: np.ndarray, target_head: np.ndarray,
                  *, weight: np.ndarray | None = None, loss_scale_deg: float = 2.0) -> tuple[EyeModelParams, float]:
    """Robust fit of the 11 parameters to known target directions; returns (params, RMS deg).

    ``target_head`` (N, 3): the direction from the gaze origin to the target in the head frame.
    Soft-L1 on angle residuals with Gaussian priors around the anatomical defaults.
    """
    a, r, left = _inputs(anchor_head_mm, ray_head, eye)
    t = np.asarray(target_head, dtype=np.float64).reshape(-1, 3)
    t = t / np.maximum(np.linalg.norm(t, axis=1, keepdims=True), 1e-12)
    w = np.ones(len(a)) if weight is None else np.asarray(weight, dtype=np.float64).reshape(-1)
    keep = np.all(np.isfinite(a), axis=1) & np.all(np.isfinite(r), axis=1) & np.all(np.isfinite(t), axis=1) & (w > 0)
    if int(keep.sum()) < 4:
        raise EyeModelError(f"samples: {int(keep.sum())} usable of {len(a)} with 3D eye geometry, need at least 4")
    a, r, left, t, sw = a[keep], r[keep], left[keep], t[keep], np.sqrt(w[keep])
    x0 = np.array(DEFAULT_EYE_MODEL.to_list())
    scale = np.array([PRIOR_CENTRE_MM] * 6 + [PRIOR_RADIUS_MM] + [PRIOR_KAPPA_DEG] * 4)

    def resid(x: np.ndarray) -> np.ndarray:
        v = _forward(x, a, r, left)
        err = np.degrees(np.arccos(np.clip(np.sum(v * t, axis=1), -1.0, 1.0)))
        return np.concatenate([err * sw, 2.0 * (x - x0) / scale])

    lo = x0 - 3.0 * scale
    hi = x0 + 3.0 * scale
    lo[6], hi[6] = 8.0, 16.0
    sol = least_squares(resid, x0, loss="soft_l1", f_scale=loss_scale_deg, bounds=(lo, hi))
    params = EyeModelParams.from_list(list(sol.x))
    v = _forward(sol.x, a, r, left)
    err = np.degrees(np.arccos(np.clip(np.sum(v * t, axis=1), -1.0, 1.0)))
    rms = float(np.sqrt(np.mean(err ** 2)))
    logger.info("eye model fit: %s samples, residual %.2f deg, pupil radius %.1f mm", len(a), rms,
                params.pupil_radius_mm)
    return params, rms
