"""The face stage: landmarks, head pose and eye centres per face camera -> ``ctx.faces``.

Runs the cameras the selector plans (selector.py: all in detection, the chosen one in tracking,
the others it asks for after that one ran) and says which ran in ``ctx.camera_run``. With
``background_checks`` the selector defers its periodic checks of the other cameras to a worker
(face_checks.py); their views reach the selector in ``ctx.camera_run.checked`` of a later
FrameSet. Each observation says what limits its view in ``view`` (typed, for the selector) and
``notes`` (words). Anything missing is said, never raised: a camera without intrinsics, no
face, a half face at the edge, a tiny face, closed eyes or non-finite landmarks end up in
``ctx.face_notes[sensor]`` or in the observation's ``notes``.
"""

from __future__ import annotations

import logging
import threading
from pathlib import Path
from typing import Literal

import cv2
import numpy as np

from gazetable.core.camera import CameraModel
from gazetable.core.models import require_model
from gazetable.core.rig import Rig
from gazetable.core.types import FaceObservation, Frame, FrameSet, ViewQuality
from gazetable.service.perception.eye_centre import localise_eye_centre
from gazetable.service.perception.face_checks import BackgroundChecks
from gazetable.service.perception.face_model import (CHILD_IPD_MM, EYE_CORNERS, EYE_LIDS, IRIS_CENTRE, IRIS_RING,
                                                     head_model_mm)
from gazetable.service.perception.head_pose import HeadPoseMethod, estimate_head_pose, frontalness_deg
from gazetable.service.perception.landmarker import CameraLandmarker, RawFace
from gazetable.service.perception.selector import CameraSelector
from gazetable.service.stage import CameraRun, FrameContext

logger = logging.getLogger(__name__)

EyeMethod = Literal["intdiff", "iris", "mix"]
CornerSource = Literal["model", "landmarks"]
MIN_EYE_WIDTH_PX = 8.0  # below this the eye region holds too few pixels for an iris


def eye_openness(landmarks_px: np.ndarray) -> np.ndarray:
    """(2,) openness 0..1 per eye from the lid gap over the eye width (open ~0.3, shut ~0.05)."""
    corners = landmarks_px[EYE_CORNERS]
    lids = landmarks_px[EYE_LIDS]
    width = np.linalg.norm(corners[:, 1] - corners[:, 0], axis=1)
    gap = np.linalg.norm(lids[:, 0] - lids[:, 1], axis=1)
    ratio = np.divide(gap, width, out=np.zeros_like(gap), where=width > 1e-6)
    return np.clip((ratio - 0.08) / 0.14, 0.0, 1.0)


def eye_region_gray(image_bgr: np.ndarray, landmarks_px: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Grey of the eyes' region only (and its top-left offset): a full 720p conversion cost ~0.4 ms.

    The region pads the corners and lids by 1.5 eye widths, more than the eye patch reaches (0.65
    widths along the eye, 0.4 across), so the patch never meets its border and the result equals
    that on the whole image.
    """
    pts = landmarks_px[np.concatenate([np.ravel(EYE_CORNERS), np.ravel(EYE_LIDS)])]
    pts = pts[np.all(np.isfinite(pts), axis=1)]
    h, w = image_bgr.shape[:2]
    if len(pts) == 0:
        return cv2.cvtColor(image_bgr, cv2.COLOR_BGR2GRAY), np.zeros(2)
    c = landmarks_px[EYE_CORNERS]
    pad = 4.0 + 1.5 * float(np.nanmax(np.linalg.norm(c[:, 1] - c[:, 0], axis=1), initial=0.0))
    lo = np.clip(np.floor(pts.min(axis=0) - pad), 0, [w, h]).astype(int)
    hi = np.clip(np.ceil(pts.max(axis=0) + pad), 0, [w, h]).astype(int)
    if np.any(hi - lo < 2):
        return cv2.cvtColor(image_bgr, cv2.COLOR_BGR2GRAY), np.zeros(2)
    return cv2.cvtColor(image_bgr[lo[1]:hi[1], lo[0]:hi[0]], cv2.COLOR_BGR2GRAY), lo.astype(np.float64)


class FaceStage:
    """Pipeline stage ``face``: one landmarker per face camera."""

    name = "face"

    def __init__(self, rig: Rig, selector: CameraSelector, *, model_path: Path | None = None,
                 head_pose_method: HeadPoseMethod = "mediapipe", eye_method: EyeMethod = "mix",
                 ipd_mm: float = CHILD_IPD_MM, min_face_px: float = 40.0,
                 corner_source: CornerSource = "model", background_checks: bool = False) -> None:
        path = model_path if model_path is not None else require_model()  # ModelError names file + hash
        self._model_path = Path(path)
        self.rig = rig
        self.selector = selector
        self.head_pose_method = head_pose_method
        self.eye_method = eye_method
        self.min_face_px = float(min_face_px)
        self.corner_source = corner_source
        self._model_mm = head_model_mm(self._model_path, ipd_mm=ipd_mm)
        self._landmarkers: dict[str, CameraLandmarker] = {}
        self._last_pose: dict[str, tuple[np.ndarray, np.ndarray]] = {}
        self._warned: set[str] = set()
        # one camera's landmarker and pose guess are used by one thread at a time (the worker
        # may be checking a camera the selector has just switched to)
        self._locks = {sid: threading.Lock() for sid in selector.sensor_ids}
        self.checks = BackgroundChecks(self.observe) if background_checks else None

    def workers(self) -> list[BackgroundChecks]:
        """The check worker (with ``background_checks``), whose thread the pipeline spec starts."""
        return [self.checks] if self.checks is not None else []

    @property
    def model_mm(self) -> np.ndarray:
        """The head model (468 x 3, mm) the head pose is fitted against; the gaze stage uses it too."""
        return self._model_mm

    def _camera(self, sensor_id: str, frame: Frame) -> CameraModel | None:
        spec = self.rig.sensors.get(sensor_id)
        if spec is None:
            return None
        cam = spec.camera
        h, w = frame.image.shape[:2]
        if (w, h) != (cam.width, cam.height):
            if sensor_id not in self._warned:
                logger.warning("%s: frame %sx%s differs from the rig's %sx%s; scaling intrinsics",
                               sensor_id, w, h, cam.width, cam.height)
                self._warned.add(sensor_id)
            cam = cam.scaled(w, h)
        return cam

    def _landmarker(self, sensor_id: str, cam: CameraModel) -> CameraLandmarker:
        lm = self._landmarkers.get(sensor_id)
        if lm is None:
            spec = self.rig.sensors[sensor_id]
            eye_cam = spec.T_table_sensor.inverse().apply(self.rig.child_eye_mm)
            uv, ok = cam.project(eye_cam[None])
            centre = (float(uv[0, 0]), float(uv[0, 1])) if ok[0] else None
            # The nominal face is ~150 mm wide; a crop ~2.6 faces wide keeps the detector happy.
            size = int(np.clip(2.6 * cam.fx * 150.0 / max(eye_cam[2], 100.0), 192, min(cam.width, cam.height)))
            lm = CameraLandmarker(sensor_id, self._model_path, expected_centre_px=centre, crop_size_px=size)
            self._landmarkers[sensor_id] = lm
        return lm

    def process(self, frameset: FrameSet, ctx: FrameContext) -> None:
        notes = ctx.face_notes
        available = [s for s in self.selector.sensor_ids if s in frameset.frames]
        for s in self.selector.sensor_ids:
            if s not in frameset.frames:
                notes[s] = "no frame in this FrameSet"
        ran: list[str] = []
        plan = self.selector.cameras_to_run(available, t_ns=frameset.t_ref_ns)
        self._run(plan.run, frameset, ctx, notes, ran)
        chosen = ctx.faces.get(self.selector.chosen) if self.selector.chosen else None
        predicted = self.predicted_frontalness(chosen) if chosen is not None else {}
        extra = self.selector.extra_cameras(ctx.faces, predicted, available, holding=plan.holding,
                                            can_defer=self.checks is not None)
        deferred = [s for s in extra.deferred if s not in ran]
        if self.checks is not None and deferred:
            self.checks.submit(deferred, frameset)
        self._run([s for s in extra.inline if s not in ran], frameset, ctx, notes, ran)
        done = self.checks.take() if self.checks is not None else []
        ctx.camera_run = CameraRun(tuple(ran), plan.holding, extra.reason, tuple(deferred),
                                   {r.sensor_id: r.observation for r in done if r.observation is not None})

    def predicted_frontalness(self, obs: FaceObservation) -> dict[str, float]:
        """Each face camera's angle to the head's forward axis, from ``obs``'s pose and the rig."""
        spec = self.rig.sensors.get(obs.sensor_id)
        if spec is None:
            return {}
        T = spec.T_table_sensor
        fwd = T.R @ np.asarray(obs.head_R_cam, dtype=np.float64)[:, 0]
        head = T.apply(np.asarray(obs.head_t_cam_mm, dtype=np.float64))
        out = {}
        for sid in self.selector.sensor_ids:
            other = self.rig.sensors.get(sid)
            if other is None:
                continue
            d = other.T_table_sensor.t - head
            n = float(np.linalg.norm(d))
            if n > 1e-6:
                out[sid] = float(np.degrees(np.arccos(np.clip(fwd @ d / n, -1.0, 1.0))))
        return out

    def _run(self, sensors: list[str], frameset: FrameSet, ctx: FrameContext, notes: dict[str, str],
             ran: list[str]) -> None:
        for sid in sensors:
            ran.append(sid)
            try:
                obs, note = self.observe(sid, frameset.frames[sid])
            except Exception as exc:  # a bad frame must not stop the other cameras
                logger.exception("%s: face stage failed on frame %s", sid, frameset.frames[sid].seq)
                obs, note = None, f"face stage error: {exc}"
            if obs is not None:
                ctx.faces[sid] = obs
            if note:
                notes[sid] = note

    def observe(self, sensor_id: str, frame: Frame) -> tuple[FaceObservation | None, str]:
        """The face in one frame, or None and why (safe to call from the check worker)."""
        lock = self._locks.get(sensor_id)
        if lock is None:
            return self._observe(sensor_id, frame)
        with lock:
            return self._observe(sensor_id, frame)

    def _observe(self, sensor_id: str, frame: Frame) -> tuple[FaceObservation | None, str]:
        cam = self._camera(sensor_id, frame)
        if cam is None:
            return None, f"{sensor_id} has no intrinsics in the rig"
        img = frame.image
        if img is None or img.ndim != 3 or img.shape[2] != 3:
            return None, f"{sensor_id}: not a BGR image"
        raw = self._landmarker(sensor_id, cam).detect(img, frame.t_ns)
        if raw is None:
            self._last_pose.pop(sensor_id, None)
            return None, "no face"
        return self._build(sensor_id, frame, cam, raw)

    def _build(self, sensor_id: str, frame: Frame, cam: CameraModel,
               raw: RawFace) -> tuple[FaceObservation | None, str]:
        lm = raw.landmarks_px
        h, w = frame.image.shape[:2]
        obs_notes: list[str] = []
        inside = (lm[:, 0] >= 0) & (lm[:, 0] < w) & (lm[:, 1] >= 0) & (lm[:, 1] < h)
        if inside.mean() < 0.98:
            obs_notes.append(f"face partly out of frame ({100 * (1 - inside.mean()):.0f}% of landmarks)")
        lo, hi = lm.min(axis=0), lm.max(axis=0)
        face_px = float(max(hi - lo))
        too_small = face_px < self.min_face_px
        if too_small:
            obs_notes.append("face too small")
        pose = estimate_head_pose(self.head_pose_method, lm, self._model_mm, cam, transform=raw.transform,
                                  guess=self._last_pose.get(sensor_id))
        if pose is None:
            self._last_pose.pop(sensor_id, None)
            return None, "head pose failed"
        R, t, rms = pose
        self._last_pose[sensor_id] = (R, t)
        corners = lm[EYE_CORNERS]  # (2 eyes, nasal/temporal, xy)
        if self.corner_source == "model":
            # The corner landmarks slide with the iris and lids; the rigid model's corners placed by
            # the head pose (fitted to 32 landmarks) stay put, so D_cp measures the eye alone.
            uv, ok = cam.project(self._model_mm[EYE_CORNERS].reshape(-1, 3) @ R.T + t)
            if ok.all() and np.all(np.isfinite(uv)):
                corners = uv.reshape(2, 2, 2)
        openness = eye_openness(lm)
        if raw.blendshapes:  # ARKit-style names refer to the subject's own eyes
            bs = np.array([raw.blendshapes.get("eyeBlinkLeft", 0.0), raw.blendshapes.get("eyeBlinkRight", 0.0)])
            openness = np.minimum(openness, np.clip(1.4 * (1.0 - bs), 0.0, 1.0))
        iris = lm[IRIS_CENTRE]
        gray, off = eye_region_gray(frame.image, lm)  # eye centres are searched in shifted coordinates
        centres = np.full((2, 2), np.nan)
        eye_missing = [False, False]
        for e, side in enumerate(("left", "right")):
            ce = corners[e]
            eye_in = bool(inside[EYE_CORNERS[e]].all() and inside[EYE_LIDS[e]].all())
            width = float(np.linalg.norm(ce[1] - ce[0]))
            if not eye_in:
                eye_missing[e] = True
                obs_notes.append(f"{side} eye missing")
                continue
            if width < MIN_EYE_WIDTH_PX:
                obs_notes.append(f"{side} eye too small ({width:.0f} px)")
                continue
            if openness[e] < 0.2:
                obs_notes.append(f"{side} eye closed")
            centres[e] = self._eye_centre(gray, ce - off, lm[EYE_LIDS[e]] - off, iris[e] - off,
                                          lm[IRIS_RING[e]] - off) + off
        frontal = frontalness_deg(R, t)
        quality = float(np.clip(inside.mean(), 0, 1) * np.clip(face_px / 120.0, 0, 1) * np.exp(-rms / 6.0))
        obs = FaceObservation(sensor_id=sensor_id, t_ns=frame.t_ns,
                              bbox_px=(float(lo[0]), float(lo[1]), float(hi[0] - lo[0]), float(hi[1] - lo[1])),
                              landmarks_px=lm, head_R_cam=R, head_t_cam_mm=t, quality=quality,
                              iris_centres_px=iris.copy(), eye_centres_px=centres, eye_corners_px=corners.copy(),
                              eye_openness=(float(openness[0]), float(openness[1])),
                              frontalness_deg=frontal, view=ViewQuality((eye_missing[0], eye_missing[1]), too_small),
                              notes=tuple(obs_notes))
        return obs, "; ".join(obs_notes)

    def _eye_centre(self, gray: np.ndarray, corners: np.ndarray, lids: np.ndarray, iris: np.ndarray,
                    ring: np.ndarray) -> np.ndarray:
        """The pupil estimate used for gaze: Eq. (1), MediaPipe's iris, or their weighted mix."""
        if self.eye_method == "iris":
            return iris.copy()
        res = localise_eye_centre(gray, corners[0], corners[1], lids_px=lids)
        if res is None:
            return iris.copy()
        if self.eye_method == "intdiff":
            return res.centre_px
        # Mix: Eq. (1) is the more precise (median e 0.009 vs 0.038 for the landmark on the twin),
        # so it wins unless it strays beyond 1.5 iris radii from the landmark (locked on a lid
        # corner or a shadow); by 2.5 radii the landmark has taken over.
        iris_r = max(float(np.mean(np.linalg.norm(ring - iris, axis=1))), 1.0)
        d = float(np.linalg.norm(res.centre_px - iris))
        w = float(np.clip((2.5 * iris_r - d) / iris_r, 0.0, 1.0))
        return w * res.centre_px + (1.0 - w) * iris

    def close(self) -> None:
        if self.checks is not None:
            self.checks.close()
        for lm in self._landmarkers.values():
            lm.close()
        self._landmarkers.clear()
