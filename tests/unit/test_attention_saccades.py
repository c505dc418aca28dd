"""Saccades are 'elsewhere' (service/attention/saccades.py): the velocity threshold and its hold-outs."""

from __future__ import annotations

import numpy as np
import pytest

from gazetable.core.geometry import direction_from_yaw_pitch
from gazetable.core.rig import default_rig
from gazetable.core.types import ELSEWHERE, FrameSet, GazeRay, vec3
from gazetable.service.attention import AttentionStage
from gazetable.service.attention.saccades import SaccadeGate
from gazetable.service.attention.stages import static_targets
from gazetable.service.stage import FrameContext

P = 33_333_333
EYE = (-650.0, 0.0, 300.0)


def _ray(k: int, yaw: float, source: str = "face") -> GazeRay:
    return GazeRay(k * P, EYE, vec3(direction_from_yaw_pitch(np.array(yaw), np.array(2.0))), 0.9, "face_centre",
                   source)  # type: ignore[arg-type]


def test_fast_turns_are_saccades_slow_ones_and_holds_are_not() -> None:
    g = SaccadeGate()
    yaws = [0.0, 0.3, 0.5, 10.0, 22.0, 30.0, 30.2, 30.1]  # fixation, a 30 deg saccade over 3 frames, fixation
    got = [g.in_saccade(_ray(k, y)) for k, y in enumerate(yaws)]
    assert got == [False, False, False, True, True, True, False, False]
    assert not g.in_saccade(_ray(8, 30.1, "blink")) and not g.in_saccade(_ray(9, 30.2))  # a held ray keeps the last
    slow = SaccadeGate()
    assert not any(slow.in_saccade(_ray(k, 1.5 * k)) for k in range(20))  # 45 deg/s: a pursuit or a turning robot
    gap = SaccadeGate()
    assert not gap.in_saccade(_ray(0, 0.0)) and not gap.in_saccade(_ray(10, 40.0))  # 0.33 s apart: not compared
    with pytest.raises(ValueError):
        SaccadeGate(threshold_deg_s=0)


def test_attention_says_elsewhere_in_flight() -> None:
    rig = default_rig()
    stage = AttentionStage(saccades=SaccadeGate())
    robot = np.asarray(rig.targets["robot"].position_mm) - np.asarray(EYE)
    out = []
    for k, yaw in enumerate([0.0, 0.2, 15.0, 0.1, 0.0]):
        d = direction_from_yaw_pitch(np.array(yaw), np.array(float(np.degrees(np.arcsin(robot[2] / np.linalg.norm(robot))))))
        ray = GazeRay(k * P, EYE, vec3(d), 0.9, "face_centre", "face")
        fs = FrameSet(k, k * P, {})
        ctx = FrameContext(fs, rig, gaze=ray, objects=static_targets(rig, k * P))
        stage.process(fs, ctx)
        out.append(ctx.attention.map_target)
    assert out == ["robot", "robot", ELSEWHERE, ELSEWHERE, "robot"]
