"""One MediaPipe Face Landmarker (Tasks API, VIDEO mode) per camera, run on a face crop.

A face 600 mm from a 1280x720, 70 deg webcam is about 150 px wide; MediaPipe's face detector
sees the whole frame at 128x128 and misses it. So we feed a square crop around where the face
is expected (the rig's nominal eye point projected into the camera, then the last face box),
keep that crop fixed while the face stays well inside it (VIDEO mode tracks in crop
coordinates), and map landmarks back to full-resolution pixels. Only the crop is converted to
RGB. Blendshapes are off by default: eye closure comes from the lid landmarks (the face stage's
eye aspect ratio), which on the twin's blinks flagged exactly the frames the blendshapes did,
and the blendshape graph cost ~1 ms of CPU per call (docs/BENCHMARKS.md "Performance").
"""

from __future__ import annotations

import logging
import threading
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import cv2
import mediapipe as mp
import numpy as np
from mediapipe.tasks.python import BaseOptions, vision

from gazetable.service.perception import mp_direct

logger = logging.getLogger(__name__)

# Call the C entry point from the caller's thread (mp_direct.py); False: mediapipe's public API
# (bench/end_to_end.py --mp-api-baseline). Read when a landmarker is built.
DIRECT_CALL = True


@dataclass(frozen=True, slots=True)
class RawFace:
    """What the landmarker saw, in full-image pixels (``landmarks_px`` (478, 2), ``z`` relative)."""

    landmarks_px: np.ndarray
    z_px: np.ndarray
    blendshapes: dict[str, float]
    transform: np.ndarray | None  # 4x4 canonical(cm) -> OpenGL camera, MediaPipe's own estimate
    crop_xywh: tuple[int, int, int, int]


class CameraLandmarker:
    """The landmarker of one camera with its crop state and strictly increasing timestamps."""

    def __init__(self, sensor_id: str, model_path: Path, *, expected_centre_px: tuple[float, float] | None = None,
                 crop_size_px: int = 480, min_confidence: float = 0.5, blendshapes: bool = False) -> None:
        self.sensor_id = sensor_id
        self._log = logger.getChild(sensor_id)
        self._opts = vision.FaceLandmarkerOptions(
            base_options=BaseOptions(model_asset_path=str(model_path)),
            running_mode=vision.RunningMode.VIDEO, num_faces=1,
            min_face_detection_confidence=min_confidence, min_face_presence_confidence=min_confidence,
            min_tracking_confidence=min_confidence,
            output_face_blendshapes=blendshapes, output_facial_transformation_matrixes=True)
        self._lm = vision.FaceLandmarker.create_from_options(self._opts)
        # The C entry point called from this thread (mp_direct.py: the API's executor hand-over
        # waits for the GIL); blendshapes only come through the API.
        self._direct = DIRECT_CALL and not blendshapes and mp_direct.direct_available(self._lm)
        if DIRECT_CALL and not self._direct and not blendshapes:
            self._log.warning("mediapipe %s: landmarker called through its public API (slower under load)",
                              getattr(mp, "__version__", "?"))
        # A fresh landmarker takes up to ~1 s to build: keep a spare built off the frame loop,
        # so a restart (after the crop moved) never stalls every camera's pipeline.
        self._spare: Any = None
        self._spare_lock = threading.Lock()
        self._spare_thread: threading.Thread | None = None
        self._prepare_spare()
        self.restarts = 0
        self._last_ts_ms = -1
        self._default_centre = expected_centre_px
        self._crop_size = int(crop_size_px)
        self._crop: tuple[int, int, int, int] | None = None
        self._misses = 0
        self._crop_moved = False

    def _prepare_spare(self, retire: Any = None) -> None:
        def build() -> None:
            if retire is not None:
                retire.close()
            lm = vision.FaceLandmarker.create_from_options(self._opts)
            with self._spare_lock:
                if self._spare is None:
                    self._spare = lm
                    return
            lm.close()
        self._spare_thread = threading.Thread(target=build, name=f"landmarker-spare:{self.sensor_id}", daemon=True)
        self._spare_thread.start()

    def _fresh_landmarker(self) -> None:
        """Swap in the spare (or build one now if it is not ready) and prepare the next spare."""
        old = self._lm
        with self._spare_lock:
            spare, self._spare = self._spare, None
        if spare is None:  # the spare is still being built (restarts in quick succession): build now
            old.close()
            self._lm = vision.FaceLandmarker.create_from_options(self._opts)
            if self._spare_thread is None or not self._spare_thread.is_alive():
                self._prepare_spare()
            return
        self._lm = spare
        self._prepare_spare(retire=old)

    def close(self, timeout_s: float = 5.0) -> None:
        if self._spare_thread is not None:  # a build takes ~1 s; a stuck one must not hold the stop
            self._spare_thread.join(timeout_s)
            if self._spare_thread.is_alive():
                self._log.error("landmarker %s: spare build still running after %.1f s; left to the process exit",
                                self.sensor_id, timeout_s)
            self._spare_thread = None
        with self._spare_lock:
            spare, self._spare = self._spare, None
        if spare is not None:
            spare.close()
        if self._lm is not None:
            self._lm.close()
            self._lm = None  # type: ignore[assignment]

    def _timestamp_ms(self, t_ns: int) -> int:
        ts = int(t_ns // 1_000_000)
        if ts <= self._last_ts_ms:  # VIDEO mode refuses non-increasing timestamps
            ts = self._last_ts_ms + 1
        self._last_ts_ms = ts
        return ts

    def _choose_crop(self, w: int, h: int) -> tuple[int, int, int, int]:
        if self._crop is not None and self._crop[0] + self._crop[2] <= w and self._crop[1] + self._crop[3] <= h:
            return self._crop
        size = min(self._crop_size, w, h)
        cx, cy = self._default_centre if self._default_centre is not None else (w / 2.0, h / 2.0)
        x0 = int(np.clip(round(cx - size / 2), 0, w - size))
        y0 = int(np.clip(round(cy - size / 2), 0, h - size))
        self._crop = (x0, y0, size, size)
        return self._crop

    def detect(self, image_bgr: np.ndarray, t_ns: int) -> RawFace | None:
        """Landmarks of the face in ``image_bgr`` or None; never raises on a bad frame."""
        if self._lm is None:
            raise RuntimeError(f"landmarker of {self.sensor_id} is closed")
        if image_bgr is None or image_bgr.ndim != 3 or image_bgr.shape[2] != 3 or image_bgr.size == 0:
            self._log.debug("not a BGR image: %s", None if image_bgr is None else image_bgr.shape)
            return None
        h, w = image_bgr.shape[:2]
        x0, y0, cw, ch = self._choose_crop(w, h)
        crop = np.ascontiguousarray(cv2.cvtColor(image_bgr[y0:y0 + ch, x0:x0 + cw], cv2.COLOR_BGR2RGB))
        if self._crop_moved:
            # VIDEO mode tracks in crop coordinates: after the crop moved, its last face is in
            # the wrong place (landmarks came out ~20 px off). A fresh landmarker detects anew;
            # the crop moves only when the face nears its edge, so this is rare.
            self._fresh_landmarker()
            self.restarts += 1
            self._crop_moved = False
        shapes: dict[str, float] = {}
        if self._direct:
            pts, mat = mp_direct.detect_for_video(self._lm, crop, self._timestamp_ms(t_ns))
        else:
            res = self._lm.detect_for_video(mp.Image(image_format=mp.ImageFormat.SRGB, data=crop),
                                            self._timestamp_ms(t_ns))
            pts = np.array([[p.x, p.y, p.z] for p in res.face_landmarks[0]], dtype=np.float64) \
                if res.face_landmarks else None
            shapes = {c.category_name: float(c.score) for c in res.face_blendshapes[0]} if res.face_blendshapes else {}
            mat = np.asarray(res.facial_transformation_matrixes[0], dtype=np.float64) \
                if res.facial_transformation_matrixes else None
        if pts is None:
            self._misses += 1
            if self._misses >= 2 and self._crop is not None and self._crop != self._prior_crop(w, h):
                self._crop = None  # back to the prior crop after losing the face
                self._crop_moved = True
            return None
        if pts.shape[0] < 478 or not np.all(np.isfinite(pts)):
            self._log.debug("landmarks incomplete or non-finite (%s points)", pts.shape[0])
            self._misses += 1
            return None
        self._misses = 0
        lm_px = pts[:, :2] * [cw, ch] + [x0, y0]
        self._update_crop(lm_px, w, h)
        return RawFace(lm_px, pts[:, 2] * cw, shapes, mat, (x0, y0, cw, ch))

    def _prior_crop(self, w: int, h: int) -> tuple[int, int, int, int]:
        keep, self._crop = self._crop, None
        prior = self._choose_crop(w, h)
        self._crop = keep
        return prior

    def _update_crop(self, lm_px: np.ndarray, w: int, h: int) -> None:
        """Keep the crop while the face is comfortably inside; else re-centre and re-size it."""
        lo, hi = lm_px.min(axis=0), lm_px.max(axis=0)
        face = float(max(hi - lo))
        want = int(np.clip(face * 2.6, 192, min(w, h)))
        if self._crop is not None:
            x0, y0, cw, ch = self._crop
            margin = 0.12 * cw
            inside = lo[0] > x0 + margin and lo[1] > y0 + margin and hi[0] < x0 + cw - margin \
                and hi[1] < y0 + ch - margin
            if inside and 0.7 < want / cw < 1.4:
                return
        c = 0.5 * (lo + hi)
        size = min(want, w, h)
        x0 = int(np.clip(round(c[0] - size / 2), 0, w - size))
        y0 = int(np.clip(round(c[1] - size / 2), 0, h - size))
        if (x0, y0, size, size) != self._crop:
            self._crop_moved = True
        self._crop = (x0, y0, size, size)
