"""The posterior's gaze error by camera-relative yaw, calibrated or not (service/attention/gaze_error.py)."""

from __future__ import annotations

import numpy as np
import pytest

from gazetable.core.geometry import direction_from_yaw_pitch
from gazetable.core.rig import default_rig
from gazetable.core.types import FrameSet, GazeRay, vec3
from gazetable.service.attention import AttentionStage
from gazetable.service.attention.gaze_error import CALIBRATED, ErrorModels, camera_yaw_deg
from gazetable.service.attention.posterior import GazeErrorModel
from gazetable.service.attention.stages import static_targets
from gazetable.service.stage import FrameContext

RIG = default_rig()
EYE = np.asarray(RIG.child_eye_mm, dtype=float)


def _ray(direction: np.ndarray, *, head_yaw_deg: float, sensor: str = "face_centre") -> GazeRay:
    head = direction_from_yaw_pitch(np.array(head_yaw_deg), np.array(0.0))
    return GazeRay(1, vec3(EYE), vec3(direction), 0.9, sensor, "face", head_direction=vec3(head),
                   head_yaw_deg=head_yaw_deg)


def test_camera_relative_yaw_is_measured_from_the_camera_that_saw_the_face() -> None:
    ahead = np.array([1.0, 0.0, 0.0])
    assert camera_yaw_deg(_ray(ahead, head_yaw_deg=0.0), RIG) == pytest.approx(11.3, abs=0.5)  # the camera sits low
    # turned 40 deg to the child's left: facing face_left (+40 deg), 40 deg off face_centre
    left = _ray(ahead, head_yaw_deg=40.0, sensor="face_left")
    assert camera_yaw_deg(left, RIG) < 15.0
    assert camera_yaw_deg(_ray(ahead, head_yaw_deg=40.0), RIG) > 38.0
    assert camera_yaw_deg(GazeRay(1, vec3(EYE), vec3(ahead), 0.9, "face_centre"), RIG) is None  # no head direction
    assert camera_yaw_deg(_ray(ahead, head_yaw_deg=0.0, sensor="nowhere"), RIG) is None


def test_calibrated_children_get_the_calibrated_error() -> None:
    models = ErrorModels(["C1"])
    assert models.for_child("C1") is CALIBRATED and models.for_child("C2") == GazeErrorModel()
    assert models.for_child(None) == GazeErrorModel()
    assert CALIBRATED.sigma_deg(0.0)[0] < GazeErrorModel().sigma_deg(0.0)[0]


def _estimate(stage: AttentionStage, ray: GazeRay, child: str) -> dict[str, float]:
    fs = FrameSet(0, 1, {})
    ctx = FrameContext(fs, RIG, child_code=child, gaze=ray, objects=static_targets(RIG, 1))
    stage.process(fs, ctx)
    return ctx.attention.posterior


def test_a_near_miss_is_eye_contact_only_for_the_wide_uncalibrated_error() -> None:
    robot = np.asarray(RIG.targets["robot"].position_mm, dtype=float)
    to = robot - EYE
    yaw = float(np.degrees(np.arctan2(to[1], to[0])))
    pitch = float(np.degrees(np.arcsin(to[2] / np.linalg.norm(to))))
    miss = _ray(direction_from_yaw_pitch(np.array(yaw + 14.0), np.array(pitch)), head_yaw_deg=0.0)
    stage = AttentionStage(error_models=ErrorModels(["CAL"]))
    assert _estimate(stage, miss, "CAL")["elsewhere"] > 0.5
    assert _estimate(stage, miss, "UNCAL")["robot"] > 0.5
    on = _ray(direction_from_yaw_pitch(np.array(yaw + 1.0), np.array(pitch)), head_yaw_deg=0.0)
    assert _estimate(stage, on, "CAL")["robot"] > 0.9
