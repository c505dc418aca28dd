"""The gaze stage: the selected face -> a filtered ``GazeRay`` in the table frame (``ctx.gaze``).

Per eye, seed 002 Eq. (2) gives head-frame angles, averaged with the 3D eye model
(calibration/eye_model.py) when the parameters carry one; the head pose turns them into the camera
frame and the rig into the table frame. Both eyes and the head direction are combined with
confidence weights as in seed 000 Eq. (2), d = alpha_e (w_l d_l + w_r d_r) + alpha_h d_h, the
head counting only as much as the eyes are doubtful. The origin comes from seed 002 Eq. (3).
Blinks and lost faces hold the last ray with decaying confidence and say so.
"""

from __future__ import annotations

import logging
from typing import Mapping

import numpy as np

from gazetable.calibration.gaze_model import DEFAULT_PARAMS, GazeModelParams, predict_head_directions
from gazetable.core.geometry import normalize, yaw_pitch_deg
from gazetable.core.rig import Rig
from gazetable.core.types import FaceObservation, FrameSet, GazeRay, vec3
from gazetable.service.perception.features import eye_feature_list, head_pose_table
from gazetable.service.perception.kalman import GazeFilter
from gazetable.service.perception.origin import gaze_origin
from gazetable.service.stage import FrameContext

logger = logging.getLogger(__name__)


class GazeStage:
    """Pipeline stage ``gaze``. Per-child parameters come in through the constructor."""

    name = "gaze"

    def __init__(self, rig: Rig, *, params: GazeModelParams = DEFAULT_PARAMS,
                 child_params: Mapping[str, GazeModelParams] | None = None, head_weight: float = 1.0,
                 depth_sensor: str | None = None, use_pupil: str = "eye_centres", filter_on: bool = True,
                 gaze_filter: GazeFilter | None = None, frontalise: bool = True,
                 mesh_mm: np.ndarray | None = None) -> None:
        self.rig = rig
        self.default_params = params
        self._child_params = dict(child_params or {})
        self.head_weight = float(head_weight)
        self.use_pupil = use_pupil
        if depth_sensor is None:
            depth = rig.by_role("child_depth")
            depth_sensor = depth[0].sensor_id if depth else None
        self.depth_sensor = depth_sensor
        self.filter_on = filter_on
        self.frontalise = frontalise
        self.filter = gaze_filter or GazeFilter()
        # The head model (the face stage's mesh): it places each eye vertically from rigid
        # landmarks (features.rigid_corners_px); None keeps the corner landmarks.
        self.mesh_mm = None if mesh_mm is None else np.asarray(mesh_mm, dtype=np.float64)

    def set_child_params(self, child_code: str, params: GazeModelParams) -> None:
        """Use freshly calibrated parameters for a child (e.g. after the wizard's 9 points)."""
        self._child_params[child_code] = params

    def params_for(self, child_code: str | None) -> GazeModelParams:
        if child_code is not None and child_code in self._child_params:
            return self._child_params[child_code]
        return self.default_params

    def process(self, frameset: FrameSet, ctx: FrameContext) -> None:
        t_ns = frameset.t_ref_ns
        obs = ctx.faces.get(ctx.selected_sensor) if ctx.selected_sensor else None
        if obs is None:
            why = ctx.selection_reason or "no face selected"
            ctx.gaze = self._held(t_ns, "held", f"face lost: {why}", ctx.selected_sensor or "")
            return
        ctx.gaze = self.estimate(obs, frameset, ctx)

    def estimate(self, obs: FaceObservation, frameset: FrameSet, ctx: FrameContext) -> GazeRay:
        """One ray from one face observation (filtered), or a held ray during a blink."""
        t_ns = frameset.t_ref_ns
        spec = self.rig.sensors.get(obs.sensor_id)
        if spec is None:
            return self._held(t_ns, "held", f"{obs.sensor_id} has no intrinsics in the rig", obs.sensor_id)
        T_table_cam = spec.T_table_sensor
        frame = frameset.frames.get(obs.sensor_id)
        cam = spec.camera
        if frame is not None and frame.image is not None and frame.image.shape[1::-1] != (cam.width, cam.height):
            cam = cam.scaled(frame.image.shape[1], frame.image.shape[0])
        if min(obs.eye_openness) < 0.2 and max(obs.eye_openness) < 0.35:
            return self._held(t_ns, "blink", "eyes closed (blink)", obs.sensor_id)
        params = self.params_for(ctx.child_code)
        T_table_head = head_pose_table(obs, T_table_cam)
        head_dir = T_table_head.R[:, 0]
        eyes = eye_feature_list(obs, use=self.use_pupil, camera=cam if self.frontalise else None, mesh_mm=self.mesh_mm)
        per_eye: dict[str, np.ndarray] = {}
        weights: dict[str, float] = {}
        for f in eyes:
            geo = f.anchor_head_mm is not None and f.ray_head is not None
            d_head = predict_head_directions(params, np.array([f.h]), np.array([f.v]), [f.eye],
                                             anchor_head_mm=np.array([f.anchor_head_mm]) if geo else None,
                                             ray_head=np.array([f.ray_head]) if geo else None)[0]
            per_eye[f.eye] = T_table_head.R @ d_head
            weights[f.eye] = f.confidence
        if per_eye:
            wsum = sum(weights.values())
            eye_dir = normalize(sum(weights[k] * per_eye[k] for k in per_eye) / max(wsum, 1e-9))
            alpha_e = float(np.clip(max(weights.values()), 0.0, 1.0))
        else:
            eye_dir, alpha_e = head_dir, 0.0
        alpha_h = self.head_weight * (1.0 - alpha_e)
        direction = normalize(alpha_e * eye_dir + alpha_h * head_dir) if alpha_e + alpha_h > 0 else head_dir
        depth_frame = frameset.frames.get(self.depth_sensor) if self.depth_sensor else None
        org = gaze_origin(obs, self.rig, depth_frame=depth_frame, depth_sensor=self.depth_sensor, camera=cam)
        origin = org.point_table_mm
        if self.filter_on:
            origin, direction = self.filter.update(t_ns, origin, direction)
        else:
            self.filter.update(t_ns, origin, direction)  # keep the hold state current
        yaw, _ = yaw_pitch_deg(head_dir)
        conf = float(np.clip((0.35 + 0.65 * alpha_e) * obs.quality ** 0.25 * (0.6 + 0.4 * org.confidence), 0, 1))
        parts = [f"{len(per_eye)} eye(s)" if per_eye else "head only (no usable eye)", f"origin by {org.method}"]
        if not params.calibrated:
            parts.append("uncalibrated model")
        return GazeRay(t_ns=t_ns, origin_mm=vec3(origin), direction=vec3(direction), confidence=conf,
                       sensor_id=obs.sensor_id, source="face",
                       left_direction=vec3(per_eye["left"]) if "left" in per_eye else None,
                       right_direction=vec3(per_eye["right"]) if "right" in per_eye else None,
                       head_direction=vec3(head_dir), head_yaw_deg=float(yaw), reason="; ".join(parts))

    def _held(self, t_ns: int, source: str, reason: str, sensor_id: str) -> GazeRay:
        held = self.filter.hold(t_ns)
        if held is None:
            return GazeRay(t_ns=t_ns, origin_mm=vec3(self.rig.child_eye_mm), direction=(1.0, 0.0, 0.0),
                           confidence=0.0, sensor_id=sensor_id, source="none",
                           reason=f"{reason}; no earlier gaze to hold")
        origin, direction, decay = held
        return GazeRay(t_ns=t_ns, origin_mm=vec3(origin), direction=vec3(direction), confidence=0.8 * decay,
                       sensor_id=sensor_id, source=source,  # type: ignore[arg-type]
                       reason=f"{reason}; last gaze held (assumed unchanged)")

    def close(self) -> None:
        pass
