"""Per-child gaze calibration: fixation detection, the Eq. (2) fit through the procedure, bad input."""

from __future__ import annotations

import numpy as np
import pytest

from gazetable.calibration.errors import CalibrationError
from gazetable.calibration.gaze_model import GazeModelParams
from gazetable.calibration.gaze_procedure import calibrate_gaze, compare_fits, default_gaze_targets, fixation_mask
from gazetable.calibration.gaze_procedure import simulate_recording
from gazetable.core.rig import default_rig

TRUE = GazeModelParams(2.2, 0.05, 2.9, -0.02)


def _recordings(*, fixates: bool = True, outliers: float = 0.2, seed: int = 0) -> list:
    rig = default_rig()
    rng = np.random.default_rng(seed)
    return [simulate_recording(tid, pos, params=TRUE, eye_mm=rig.child_eye_mm, rng=rng, outlier_frac=outliers,
                               fixates=fixates) for tid, pos in default_gaze_targets(rig).items()]


def test_nine_default_targets_include_the_robot() -> None:
    t = default_gaze_targets(default_rig())
    assert len(t) == 9 and "robot" in t


def test_fixation_needs_half_a_second_of_stable_gaze() -> None:
    t = (np.arange(60) * 1e9 / 30).astype(np.int64)
    th = np.where(np.arange(60) < 30, np.linspace(-60, 60, 60), 5.0)  # moving for 1 s, then still 1 s
    m = fixation_mask(t, th, np.zeros(60))
    assert m[35:].all() and not m[:20].any()
    short = np.where((np.arange(60) > 40) & (np.arange(60) < 50), 5.0, np.linspace(-90, 90, 60))
    assert not fixation_mask(t, short, np.zeros(60)).any()  # 0.3 s of stillness is not a fixation


def test_procedure_recovers_known_parameters_with_outliers() -> None:
    res = calibrate_gaze(_recordings(), child="C01")
    p = res.params
    assert len(res.fixated) == 9 and not res.missed
    assert p.a0 == pytest.approx(TRUE.a0, rel=0.1) and p.b0 == pytest.approx(TRUE.b0, rel=0.1)
    assert p.a1 == pytest.approx(TRUE.a1, abs=0.02) and p.b1 == pytest.approx(TRUE.b1, abs=0.02)
    assert compare_fits(TRUE, p) < 1.5
    assert compare_fits(GazeModelParams(), p) > compare_fits(TRUE, p)  # better than the anatomical default


def test_child_who_does_not_fixate_gets_advice() -> None:
    with pytest.raises(CalibrationError, match="fixated only 0 of 9") as e:
        calibrate_gaze(_recordings(fixates=False), child="C02")
    assert "steadily" in e.value.todo and "0.5 s" in e.value.todo
