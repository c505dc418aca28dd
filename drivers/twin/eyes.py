"""Eye anatomy of the twin child: optical vs visual axis (kappa), per-seed looks, lid motion.

Eye frame: origin at the eyeball centre, +x the optical axis, y to the person's left, z up (at
rest it equals the head frame). The visual axis is the optical axis turned by kappa (nasal and
up). Given a fixation point, each eye turns (Fick: yaw then pitch, no torsion) so that its
*visual* axis passes through the point; the truth reports that visual axis exactly.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass

import numpy as np

from gazetable.core.geometry import direction_from_yaw_pitch, normalize, yaw_pitch_deg
from gazetable.drivers.twin.head import EYEBALL_RADIUS_MM

logger = logging.getLogger(__name__)

IRIS_PALETTE_RGB = np.array([[0.35, 0.22, 0.12], [0.22, 0.14, 0.08], [0.30, 0.42, 0.55], [0.36, 0.45, 0.30],
                             [0.45, 0.35, 0.20], [0.18, 0.28, 0.45]])
HAIR_PALETTE_RGB = np.array([[0.10, 0.07, 0.05], [0.25, 0.16, 0.09], [0.50, 0.36, 0.20], [0.70, 0.58, 0.38],
                             [0.05, 0.04, 0.04], [0.40, 0.20, 0.10]])


@dataclass(frozen=True, slots=True)
class EyeLooks:
    """Per-seed appearance and anatomy of one child."""

    iris_radius_mm: float
    pupil_radius_mm: float
    kappa_nasal_deg: float
    kappa_up_deg: float
    iris_rgb: np.ndarray
    hair_rgb: np.ndarray
    skin_tint: np.ndarray
    iris_seed: float

    @staticmethod
    def from_seed(seed: int) -> "EyeLooks":
        rng = np.random.default_rng(np.random.SeedSequence([seed, 0xE7E5]))
        tone = rng.uniform(0.55, 1.12)
        tint = np.clip(np.array([1.0, 0.97, 0.95]) * tone + rng.normal(0, 0.03, 3), 0.3, 1.25)
        return EyeLooks(
            iris_radius_mm=float(rng.uniform(5.6, 6.1)),
            pupil_radius_mm=float(rng.uniform(1.6, 2.6)),
            kappa_nasal_deg=float(np.clip(rng.normal(5.0, 1.0), 2.5, 7.5)),
            kappa_up_deg=float(np.clip(rng.normal(1.5, 0.5), 0.0, 3.0)),
            iris_rgb=IRIS_PALETTE_RGB[rng.integers(len(IRIS_PALETTE_RGB))] * rng.uniform(0.8, 1.2),
            hair_rgb=HAIR_PALETTE_RGB[rng.integers(len(HAIR_PALETTE_RGB))] * rng.uniform(0.85, 1.15),
            skin_tint=tint,
            iris_seed=float(rng.uniform(0, 100)),
        )

    def kappa_dir(self, eye: str) -> np.ndarray:
        """The visual axis in eye coordinates; nasal is -y for the left eye, +y for the right."""
        nasal = -self.kappa_nasal_deg if eye == "left" else self.kappa_nasal_deg
        return direction_from_yaw_pitch(np.array(nasal), np.array(self.kappa_up_deg))


def fick_rotation(yaw_deg: float, pitch_deg: float) -> np.ndarray:
    """Eye-in-head rotation: yaw about z, then pitch up about the turned y axis (no torsion)."""
    cy, sy = np.cos(np.radians(yaw_deg)), np.sin(np.radians(yaw_deg))
    cp, sp = np.cos(np.radians(pitch_deg)), np.sin(np.radians(pitch_deg))
    Rz = np.array([[cy, -sy, 0.0], [sy, cy, 0.0], [0.0, 0.0, 1.0]])
    Ry = np.array([[cp, 0.0, -sp], [0.0, 1.0, 0.0], [sp, 0.0, cp]])
    return Rz @ Ry


def aim_eye(visual_dir_head: np.ndarray, kappa_dir: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Rotation (head <- eye) whose visual axis points along ``visual_dir_head``; also returns the
    achieved visual axis (head frame), equal to the request to ~1e-9 after a few fixed-point steps."""
    want_yaw, want_pitch = (float(a) for a in yaw_pitch_deg(normalize(visual_dir_head)))
    k_yaw, k_pitch = (float(a) for a in yaw_pitch_deg(kappa_dir))
    yaw, pitch = want_yaw - k_yaw, want_pitch - k_pitch
    for _ in range(6):
        R = fick_rotation(yaw, pitch)
        got_yaw, got_pitch = (float(a) for a in yaw_pitch_deg(R @ kappa_dir))
        yaw += want_yaw - got_yaw
        pitch += want_pitch - got_pitch
    R = fick_rotation(yaw, pitch)
    return R, R @ kappa_dir


def upper_lid_offset_mm(R_head_eye: np.ndarray, *, eyeball_radius_mm: float = EYEBALL_RADIUS_MM) -> float:
    """Vertical displacement of the upper lid (mm, + up): it tracks the top of the iris."""
    optical = R_head_eye[:, 0]
    return float(0.9 * eyeball_radius_mm * np.clip(optical[2], -0.6, 0.6))


def blink_closure(t_s: float, blink_starts_s: np.ndarray, *, close_s: float = 0.08, shut_s: float = 0.05,
                  open_s: float = 0.15) -> float:
    """Lid closure 0..1 of a blink profile (fast close, short shut, slower open)."""
    if len(blink_starts_s) == 0:
        return 0.0
    dt = t_s - np.asarray(blink_starts_s, dtype=np.float64)
    dt = dt[(dt >= 0.0) & (dt < close_s + shut_s + open_s)]
    if len(dt) == 0:
        return 0.0
    d = float(dt.min())
    if d < close_s:
        return d / close_s
    if d < close_s + shut_s:
        return 1.0
    return 1.0 - (d - close_s - shut_s) / open_s
