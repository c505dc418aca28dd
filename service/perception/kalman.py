"""A gated constant-velocity Kalman filter on the gaze ray (direction angles and origin).

State per axis is (value, rate). Direction is filtered as table-frame yaw/pitch (degrees),
the origin as x, y, z (mm). A measurement whose innovation exceeds ``gate_sigma`` standard
deviations is a saccade (or a head jump): the filter re-starts at the measurement instead of
dragging toward it, so fixations are smoothed and saccades are not lagged. During a blink or
a lost face :meth:`hold` returns the last state with confidence decaying with time.
"""

from __future__ import annotations

import logging
import math
from dataclasses import dataclass

import numpy as np

from gazetable.core.geometry import direction_from_yaw_pitch, yaw_pitch_deg

logger = logging.getLogger(__name__)


@dataclass(slots=True)
class _CV:
    """Independent constant-velocity filters over n axes, vectorised."""

    q: float  # process noise (acceleration spectral density), units^2 / s^3
    r: float  # measurement variance, units^2
    x: np.ndarray | None = None  # (n, 2)
    P: np.ndarray | None = None  # (n, 2, 2)

    def reset(self, z: np.ndarray) -> None:
        n = z.shape[0]
        self.x = np.stack([z, np.zeros(n)], axis=1)
        self.P = np.tile(np.diag([self.r, 100.0 * self.r]), (n, 1, 1))

    def predict(self, dt: float) -> None:
        F = np.array([[1.0, dt], [0.0, 1.0]])
        Q = self.q * np.array([[dt ** 3 / 3, dt ** 2 / 2], [dt ** 2 / 2, dt]])
        self.x = self.x @ F.T
        self.P = F @ self.P @ F.T + Q

    def innovation_sigma(self, z: np.ndarray) -> np.ndarray:
        S = self.P[:, 0, 0] + self.r
        return np.abs(z - self.x[:, 0]) / np.sqrt(S)

    def update(self, z: np.ndarray) -> None:
        S = self.P[:, 0, 0] + self.r
        K = self.P[:, :, 0] / S[:, None]
        y = z - self.x[:, 0]
        self.x = self.x + K * y[:, None]
        H = np.array([1.0, 0.0])
        self.P = self.P - K[:, :, None] * (H @ self.P)[:, None, :]


class GazeFilter:
    """Smooths rays over time; ``update`` for a seen face, ``hold`` for blinks and lost faces."""

    def __init__(self, *, direction_noise_deg: float = 1.5, direction_accel_deg: float = 10.0,
                 origin_noise_mm: float = 8.0, origin_accel_mm: float = 100.0, gate_sigma: float = 3.0,
                 hold_tau_s: float = 1.0, max_gap_s: float = 0.5) -> None:
        self._dir = _CV(direction_accel_deg ** 2, direction_noise_deg ** 2)
        self._org = _CV(origin_accel_mm ** 2, origin_noise_mm ** 2)
        self.gate_sigma = float(gate_sigma)
        self.hold_tau_s = float(hold_tau_s)
        self.max_gap_s = float(max_gap_s)
        self._t_ns: int | None = None
        self._last_seen_ns: int | None = None
        self.saccades = 0

    def reset(self) -> None:
        self._t_ns = None
        self._last_seen_ns = None

    def update(self, t_ns: int, origin_mm: np.ndarray, direction: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Filter one measurement; returns the smoothed (origin, unit direction)."""
        yaw, pitch = yaw_pitch_deg(np.asarray(direction, dtype=np.float64))
        zd = np.array([float(yaw), float(pitch)])
        zo = np.asarray(origin_mm, dtype=np.float64).reshape(3)
        dt = None if self._t_ns is None else (t_ns - self._t_ns) / 1e9
        if dt is None or dt <= 0 or dt > self.max_gap_s or self._dir.x is None:
            self._dir.reset(zd)
            self._org.reset(zo)
        else:
            self._dir.predict(dt)
            self._org.predict(dt)
            # Yaw wraps at +-180; unwrap the measurement next to the prediction.
            zd[0] = self._dir.x[0, 0] + ((zd[0] - self._dir.x[0, 0] + 180.0) % 360.0 - 180.0)
            if np.max(self._dir.innovation_sigma(zd)) > self.gate_sigma:
                self.saccades += 1
                self._dir.reset(zd)
            else:
                self._dir.update(zd)
            if np.max(self._org.innovation_sigma(zo)) > self.gate_sigma:
                self._org.reset(zo)
            else:
                self._org.update(zo)
        self._t_ns = t_ns
        self._last_seen_ns = t_ns
        return self.state()

    def state(self) -> tuple[np.ndarray, np.ndarray]:
        if self._dir.x is None or self._org.x is None:
            raise RuntimeError("gaze filter has no state yet")
        d = direction_from_yaw_pitch(self._dir.x[0, 0], self._dir.x[1, 0])
        return self._org.x[:, 0].copy(), np.asarray(d, dtype=np.float64)

    def hold(self, t_ns: int) -> tuple[np.ndarray, np.ndarray, float] | None:
        """The last ray, unchanged (seed 000: "assumed unchanged"), and its decayed confidence."""
        if self._last_seen_ns is None or self._dir.x is None:
            return None
        age_s = max(0.0, (t_ns - self._last_seen_ns) / 1e9)
        self._t_ns = t_ns
        self._dir.x[:, 1] = 0.0  # do not extrapolate a saccade through a blink
        self._org.x[:, 1] = 0.0
        org, d = self.state()
        return org, d, math.exp(-age_s / self.hold_tau_s)
