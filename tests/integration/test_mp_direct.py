"""The landmarker's direct C call (mp_direct.py) against mediapipe's public API, on a real photo."""

from __future__ import annotations

import cv2
import mediapipe as mp
import numpy as np
import pytest
from mediapipe.tasks.python import BaseOptions, vision

from gazetable.core.models import FACE_LANDMARKER, default_data_dir
from gazetable.service.perception import mp_direct
from gazetable.service.perception.landmarker import CameraLandmarker
from tests.integration.test_perception_face import astronaut_frame

MODEL = default_data_dir() / "models" / FACE_LANDMARKER.filename
pytestmark = pytest.mark.skipif(not MODEL.exists(), reason="face landmarker model not fetched (gazetable models fetch)")


def _landmarker() -> vision.FaceLandmarker:
    opts = vision.FaceLandmarkerOptions(base_options=BaseOptions(model_asset_path=str(MODEL)),
                                        running_mode=vision.RunningMode.VIDEO, num_faces=1,
                                        output_facial_transformation_matrixes=True)
    return vision.FaceLandmarker.create_from_options(opts)


def _crops() -> list[np.ndarray]:
    """The face moving a little across six frames, then a blank one (no face)."""
    out = [np.ascontiguousarray(cv2.cvtColor(astronaut_frame(scale=1.2, centre=(640 + 6 * k, 360 - 3 * k))[
        120:600, 400:880], cv2.COLOR_BGR2RGB)) for k in range(6)]
    return out + [np.full((480, 480, 3), 90, np.uint8)]


def test_the_pinned_mediapipe_has_what_the_direct_call_needs():
    with _landmarker() as lm:
        assert mp_direct.direct_available(lm)
    assert not mp_direct.direct_available(object())


def test_direct_call_gives_the_apis_landmarks_and_transform_exactly():
    crops = _crops()
    with _landmarker() as api, _landmarker() as direct:
        for k, rgb in enumerate(crops):
            ts = 1000 + 33 * k
            res = api.detect_for_video(mp.Image(image_format=mp.ImageFormat.SRGB, data=rgb), ts)
            pts, mat = mp_direct.detect_for_video(direct, rgb, ts)
            if k == len(crops) - 1:
                assert not res.face_landmarks and pts is None and mat is None
                continue
            want = np.array([[p.x, p.y, p.z] for p in res.face_landmarks[0]], dtype=np.float64)
            assert pts is not None and pts.shape == (478, 3)
            np.testing.assert_array_equal(pts, want)
            np.testing.assert_array_equal(mat, np.asarray(res.facial_transformation_matrixes[0], dtype=np.float64))


def test_a_failed_call_raises_like_the_api():
    with _landmarker() as lm:
        rgb = _crops()[0]
        mp_direct.detect_for_video(lm, rgb, 5000)
        with pytest.raises((ValueError, RuntimeError)):  # VIDEO mode refuses a timestamp going back
            mp_direct.detect_for_video(lm, rgb, 4000)
        pts, _ = mp_direct.detect_for_video(lm, rgb, 5033)  # and the landmarker still works after it
        assert pts is not None and pts.shape == (478, 3)


def test_camera_landmarker_uses_it_and_matches_the_api_path():
    img = astronaut_frame(scale=1.2)
    fast = CameraLandmarker("face_centre", MODEL, expected_centre_px=(640, 360))
    slow = CameraLandmarker("face_centre", MODEL, expected_centre_px=(640, 360))
    slow._direct = False  # the public API path, as on a mediapipe without the attributes
    try:
        assert fast._direct
        for k in range(3):
            a, b = fast.detect(img, k * 33_333_333), slow.detect(img, k * 33_333_333)
            assert a is not None and b is not None
            np.testing.assert_array_equal(a.landmarks_px, b.landmarks_px)
            np.testing.assert_array_equal(a.transform, b.transform)
            assert a.crop_xywh == b.crop_xywh
    finally:
        fast.close()
        slow.close()
