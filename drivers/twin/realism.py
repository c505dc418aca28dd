"""The realism probe: MediaPipe's face landmarker run on twin renders (tests and benchmarks).

It reports whether the face is found, the landmarker's head yaw/pitch relative to the camera
(from its facial transformation matrix) and the iris-centre landmarks, so they can be compared
with the twin's truth (:func:`truth_yaw_pitch_deg`).
"""

from __future__ import annotations

import logging
from dataclasses import dataclass

import numpy as np

from gazetable.core.geometry import Pose

logger = logging.getLogger(__name__)

IRIS_CENTRE = {"right": 468, "left": 473}  # the person's eyes


@dataclass(frozen=True, slots=True)
class ProbeResult:
    landmarks_px: np.ndarray  # (478, 2)
    yaw_deg: float            # + when the face turns toward the image's +x
    pitch_deg: float
    iris_px: dict[str, np.ndarray]


class FaceProbe:
    """A MediaPipe face landmarker in image mode (close it explicitly)."""

    def __init__(self) -> None:
        from mediapipe.tasks.python import BaseOptions, vision

        from gazetable.core.models import require_model
        opts = vision.FaceLandmarkerOptions(base_options=BaseOptions(model_asset_path=str(require_model())),
                                            output_facial_transformation_matrixes=True, num_faces=1)
        self._lm = vision.FaceLandmarker.create_from_options(opts)

    def detect(self, bgr: np.ndarray, *, centre_crop: bool = False) -> ProbeResult | None:
        """Landmarks in full-image pixels, or ``None`` when no face is found.

        The whole frame by default. ``centre_crop`` runs the landmarker on the central square (the
        face cameras aim at the head), as a face tracker's region of interest would: MediaPipe's
        short-range detector letterboxes the frame to 128 px, where a face 600 mm from a 70 deg
        webcam is only ~20 px wide, so dim, small faces are found more reliably in the crop.
        """
        import mediapipe as mp
        h, w = bgr.shape[:2]
        x0 = (w - h) // 2 if centre_crop and w > h else 0
        img = bgr[:, x0:x0 + h] if x0 else bgr
        ch, cw = img.shape[:2]
        res = self._lm.detect(mp.Image(image_format=mp.ImageFormat.SRGB, data=np.ascontiguousarray(img[:, :, ::-1])))
        if not res.face_landmarks:
            return None
        pts = np.array([[p.x * cw + x0, p.y * ch] for p in res.face_landmarks[0]])
        R = np.asarray(res.facial_transformation_matrixes[0])[:3, :3]
        z = R[:, 2]  # the face's outward axis in MediaPipe's camera frame (y up, z to the viewer)
        yaw = float(np.degrees(np.arctan2(z[0], z[2])))
        pitch = float(np.degrees(np.arctan2(z[1], np.hypot(z[0], z[2]))))
        return ProbeResult(pts, yaw, pitch, {e: pts[i] for e, i in IRIS_CENTRE.items()})

    def close(self) -> None:
        self._lm.close()

    def __enter__(self) -> "FaceProbe":
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def truth_yaw_pitch_deg(head_R_table: np.ndarray, T_table_cam: Pose) -> tuple[float, float]:
    """The head's yaw/pitch relative to a camera, in the probe's convention (0 = facing it)."""
    f = T_table_cam.inverse().rotate(np.asarray(head_R_table)[:, 0])  # head forward in OpenCV axes
    yaw = float(np.degrees(np.arctan2(f[0], -f[2])))
    pitch = float(np.degrees(np.arctan2(-f[1], np.hypot(f[0], f[2]))))
    return yaw, pitch
