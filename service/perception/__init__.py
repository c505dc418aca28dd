"""Perception (issue 4): face landmarks and head pose, Eq. (1) eye centres, Eq. (2) gaze model,
Eq. (3) gaze origin, temporal filtering and detection/tracking camera selection.

The composition root builds the three stages with :func:`build_perception_stages` and puts them
in the pipeline in order face -> selector -> gaze.
"""

from __future__ import annotations

import logging
from pathlib import Path
from typing import Mapping

from gazetable.calibration.gaze_model import DEFAULT_PARAMS, GazeModelParams
from gazetable.core.rig import Rig
from gazetable.service.perception.face_stage import CornerSource, EyeMethod, FaceStage
from gazetable.service.perception.gaze_stage import GazeStage
from gazetable.service.perception.head_pose import HeadPoseMethod
from gazetable.service.perception.selector import CameraSelector, SelectorStage

logger = logging.getLogger(__name__)

__all__ = ["CameraSelector", "FaceStage", "GazeStage", "SelectorStage", "build_perception_stages"]


def build_perception_stages(rig: Rig, *, face_sensors: list[str] | None = None, model_path: Path | None = None,
                            params: GazeModelParams = DEFAULT_PARAMS,
                            child_params: Mapping[str, GazeModelParams] | None = None,
                            head_pose_method: HeadPoseMethod = "mediapipe", eye_method: EyeMethod = "mix",
                            frontal_limit_deg: Mapping[str, float] | None = None,
                            check_period: int = 10, corner_source: CornerSource = "model",
                            background_checks: bool = False) -> tuple[FaceStage, SelectorStage, GazeStage]:
    """Face, selector and gaze stages sharing one camera selector.

    ``face_sensors`` defaults to the rig's ``face_cam`` sensors; naming one the rig lacks is an
    error here (at start-up) rather than a silent gap later. A missing or mismatched landmarker
    model raises :class:`gazetable.core.models.ModelError` naming the file and expected hash.
    ``background_checks``: the selector's periodic checks in a worker thread (the daemon's
    wiring; offline benchmarks keep them inline, where their cost is counted in the stage).
    """
    sensors = face_sensors if face_sensors is not None else [s.sensor_id for s in rig.by_role("face_cam")]
    rig.require(list(sensors))
    selector = CameraSelector(tuple(sensors), check_period=check_period,
                              frontal_limit_deg=dict(frontal_limit_deg or {}))
    face = FaceStage(rig, selector, model_path=model_path, head_pose_method=head_pose_method,
                     eye_method=eye_method, corner_source=corner_source, background_checks=background_checks)
    return face, SelectorStage(selector), GazeStage(rig, params=params, child_params=child_params,
                                                    mesh_mm=face.model_mm)
