"""MediaPipe's face landmarker called from the frame loop's own thread, landmarks read as arrays.

mediapipe 1.2's Tasks API sends every C call of a landmarker (detect, then free the result)
through that landmarker's own one-thread executor and turns the 478 landmarks into Python
objects. Each hand-over between the two threads needs the GIL back, and with the analysis and
mapping threads busy that wait is up to a switch interval (5 ms) per hand-over: in
``bench/mp_direct.py`` a detect took p95 44 ms through the API against 28 ms called directly
beside a busy Python thread (14 -> 13 ms without one), with identical landmarks.

The executor exists to serialise calls into one landmarker; this module calls the same C entry
points of the same instance, from the one thread that ever calls it (the perception thread; the
spare landmarker is only built and closed elsewhere), so calls stay serialised. It relies on
the attributes of the pinned mediapipe (``constraints.txt``); :func:`direct_available` checks
them and the landmarker falls back to the public API when they are missing.
"""

from __future__ import annotations

import ctypes
import logging
from typing import Any

import mediapipe as mp
import numpy as np

logger = logging.getLogger(__name__)

try:  # private modules of the pinned mediapipe: absent in another version, then the API is used
    from mediapipe.tasks.python.components.containers import landmark_c
    from mediapipe.tasks.python.core import mediapipe_c_utils
    from mediapipe.tasks.python.vision import face_landmarker as _fl
    _IMPORTED = True
except ImportError:  # pragma: no cover - depends on the installed mediapipe
    _IMPORTED = False

# x, y, z are the first three floats of MpNormalizedLandmarkC; the rest (visibility, presence,
# name) is skipped by the stride.
_XYZ = None if not _IMPORTED else np.dtype(
    {"names": ["x", "y", "z"], "formats": ["<f4"] * 3, "offsets": [0, 4, 8],
     "itemsize": ctypes.sizeof(landmark_c.MpNormalizedLandmarkC)})


def direct_available(landmarker: Any) -> bool:
    """Whether ``landmarker`` (a ``vision.FaceLandmarker``) exposes what the direct call needs."""
    if not _IMPORTED:
        return False
    raw = getattr(getattr(landmarker, "_lib", None), "_lib", None)
    return (raw is not None and getattr(landmarker, "_handle", None) is not None
            and all(hasattr(raw, n) for n in ("MpFaceLandmarkerDetectForVideo", "MpFaceLandmarkerCloseResult",
                                               "MpErrorFree"))
            and getattr(raw.MpFaceLandmarkerDetectForVideo, "argtypes", None) is not None)


def detect_for_video(landmarker: Any, rgb: np.ndarray, timestamp_ms: int) -> tuple[np.ndarray | None,
                                                                                  np.ndarray | None]:
    """(landmarks (N, 3) float64 normalised to the image, 4x4 transform or None) of the first
    face, or (None, None) when there is none; raises what the API would on a failed call."""
    raw = landmarker._lib._lib  # the ctypes library; argtypes were set when the API wrapped it
    image = mp.Image(image_format=mp.ImageFormat.SRGB, data=rgb)
    result = _fl.MpFaceLandmarkerResultC()
    err = ctypes.c_char_p()
    status = raw.MpFaceLandmarkerDetectForVideo(landmarker._handle, image._image_ptr, None, int(timestamp_ms),
                                                ctypes.byref(result), ctypes.byref(err))
    try:
        mediapipe_c_utils.handle_status(status, err)
    finally:
        if err.value is not None:
            raw.MpErrorFree(err)
    try:
        if result.face_landmarks_count == 0:
            return None, None
        face = result.face_landmarks[0]
        n = int(face.landmarks_count)
        if n == 0:
            return np.zeros((0, 3)), None
        buf = (ctypes.c_char * (n * _XYZ.itemsize)).from_address(ctypes.addressof(face.landmarks.contents))
        a = np.frombuffer(buf, dtype=_XYZ)
        pts = np.stack([a["x"], a["y"], a["z"]], axis=1).astype(np.float64)  # a copy: the result is freed below
        mat = None
        if result.facial_transformation_matrixes_count > 0:
            m = result.facial_transformation_matrixes[0].to_numpy()
            mat = np.asarray(m, dtype=np.float64) if m.size else None
        return pts, mat
    finally:
        raw.MpFaceLandmarkerCloseResult(ctypes.byref(result))
