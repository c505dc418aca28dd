"""The gated constant-velocity gaze filter: smooth fixations, unlagged saccades, decaying holds."""

from __future__ import annotations

import numpy as np

from gazetable.core.geometry import angle_between_deg, direction_from_yaw_pitch
from gazetable.service.perception.kalman import GazeFilter

DT_NS = 33_333_333


def test_fixation_noise_is_smoothed():
    rng = np.random.default_rng(0)
    f = GazeFilter(direction_noise_deg=1.5)
    truth = direction_from_yaw_pitch(np.array(10.0), np.array(-20.0))
    raw, filt = [], []
    for k in range(60):
        meas = direction_from_yaw_pitch(np.array(10.0 + rng.normal(0, 1.5)), np.array(-20.0 + rng.normal(0, 1.5)))
        _, d = f.update(k * DT_NS, np.array([-650.0, 0, 300]) + rng.normal(0, 8, 3), meas)
        if k >= 20:
            raw.append(angle_between_deg(meas, truth))
            filt.append(angle_between_deg(d, truth))
    assert np.mean(filt) < 0.6 * np.mean(raw)


def test_saccade_is_not_lagged():
    f = GazeFilter()
    a = direction_from_yaw_pitch(np.array(0.0), np.array(-20.0))
    b = direction_from_yaw_pitch(np.array(25.0), np.array(-10.0))
    for k in range(20):
        f.update(k * DT_NS, np.zeros(3), a)
    _, d = f.update(20 * DT_NS, np.zeros(3), b)
    assert angle_between_deg(d, b) < 0.5
    assert f.saccades == 1


def test_hold_keeps_direction_with_decaying_confidence_and_nothing_before_first_update():
    f = GazeFilter(hold_tau_s=1.0)
    assert f.hold(0) is None
    a = direction_from_yaw_pitch(np.array(5.0), np.array(-5.0))
    for k in range(10):
        f.update(k * DT_NS, np.zeros(3), a)
    o1, d1, c1 = f.hold(10 * DT_NS)
    o2, d2, c2 = f.hold(40 * DT_NS)
    assert angle_between_deg(d2, a) < 0.2 and c2 < c1 < 1.0
    assert abs(c2 - np.exp(-31 * DT_NS / 1e9)) < 1e-6
