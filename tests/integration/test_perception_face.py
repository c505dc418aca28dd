"""The real face stage (MediaPipe Face Landmarker) on a real photo, and its bad inputs."""

from __future__ import annotations

import cv2
import numpy as np
import pytest
import skimage.data

from gazetable.core.models import FACE_LANDMARKER, ModelError, default_data_dir
from gazetable.core.rig import default_rig
from gazetable.core.types import Frame, FrameSet
from gazetable.service.perception import build_perception_stages
from gazetable.service.perception.head_pose import frontalness_deg
from gazetable.service.stage import FrameContext

CAMS = ("face_right", "face_centre", "face_left")
pytestmark = pytest.mark.skipif(not (default_data_dir() / "models" / FACE_LANDMARKER.filename).exists(),
                                reason="face landmarker model not fetched (gazetable models fetch)")


def astronaut_frame(scale: float = 1.6, centre: tuple[int, int] = (640, 360)) -> np.ndarray:
    """The astronaut's face pasted into a grey 1280x720 frame (clipped at the edges)."""
    face = cv2.resize(cv2.cvtColor(skimage.data.astronaut(), cv2.COLOR_RGB2BGR)[0:300, 100:370], None,
                      fx=scale, fy=scale)
    img = np.full((720, 1280, 3), 90, np.uint8)
    y0, x0 = centre[1] - face.shape[0] // 2, centre[0] - face.shape[1] // 2
    ys, xs, ye, xe = max(0, y0), max(0, x0), min(720, y0 + face.shape[0]), min(1280, x0 + face.shape[1])
    img[ys:ye, xs:xe] = face[ys - y0:ye - y0, xs - x0:xe - x0]
    return img


def run(stages, images: dict[str, np.ndarray], k: int) -> FrameContext:
    rig = stages[0].rig
    frames = {s: Frame(s, k, k * 33_333_333, im) for s, im in images.items()}
    fs = FrameSet(k, k * 33_333_333, frames)
    ctx = FrameContext(fs, rig)
    for st in stages:
        st.process(fs, ctx)
    return ctx


@pytest.fixture(scope="module")
def stages():
    st = build_perception_stages(default_rig())
    yield st
    for s in st:
        s.close()


def test_real_face_gives_pose_eyes_and_a_gaze_ray(stages):
    blank = np.full((720, 1280, 3), 90, np.uint8)
    imgs = {"face_right": blank, "face_centre": astronaut_frame(), "face_left": blank}
    for k in range(3):
        ctx = run(stages, imgs, k)
    obs = ctx.faces["face_centre"]
    assert ctx.selected_sensor == "face_centre" and obs.landmarks_px.shape == (478, 2)
    assert obs.frontalness_deg < 15.0 and obs.notes == ()
    assert obs.frontalness_deg == pytest.approx(frontalness_deg(obs.head_R_cam, obs.head_t_cam_mm))
    assert 400 < obs.head_t_cam_mm[2] < 1500  # a photo of an adult read as a child's size: roughly metric
    iris_r = np.linalg.norm(obs.landmarks_px[474] - obs.landmarks_px[473])
    assert np.all(np.linalg.norm(obs.eye_centres_px - obs.iris_centres_px, axis=1) < iris_r)
    assert min(obs.eye_openness) > 0.5
    g = ctx.gaze
    assert g.source == "face" and g.sensor_id == "face_centre" and 0 < g.confidence <= 1
    assert np.isclose(np.linalg.norm(g.direction), 1.0) and g.direction[0] > 0.5  # toward the robot side
    assert ctx.camera_run.ran == ("face_centre",)  # tracking: one camera


def test_mediapipe_and_pnp_head_pose_agree_on_a_frontal_photo():
    rig = default_rig()
    img = {"face_centre": astronaut_frame()}
    fronts = {}
    for method in ("pnp", "mediapipe"):
        st = build_perception_stages(rig, face_sensors=["face_centre"], head_pose_method=method)
        try:
            for k in range(2):
                ctx = run(st, img, k)
            fronts[method] = ctx.faces["face_centre"].head_R_cam[:, 0]
        finally:
            for s in st:
                s.close()
    cos = float(fronts["pnp"] @ fronts["mediapipe"])
    assert np.degrees(np.arccos(min(1.0, cos))) < 8.0


def test_bad_inputs_are_reported_not_raised(stages):
    face, _, _ = stages
    blank = np.full((720, 1280, 3), 90, np.uint8)
    notes_of = lambda ctx: ctx.face_notes  # noqa: E731
    ctx = run(stages, {s: blank for s in CAMS}, 10)
    assert all(notes_of(ctx)[s] == "no face" for s in CAMS)
    assert ctx.gaze.source in ("held", "none") and "no face in any camera" in ctx.gaze.reason
    ctx = run(stages, {"face_centre": astronaut_frame(centre=(1240, 360))}, 11)  # half out of frame
    n = notes_of(ctx)["face_centre"]
    assert n == "no face" or "out of frame" in n or "eye missing" in n
    assert ctx.gaze is not None
    ctx = run(stages, {"face_centre": astronaut_frame(scale=0.15)}, 12)  # ~15 px face
    n = notes_of(ctx)["face_centre"]
    assert n == "no face" or "too small" in n
    ctx = run(stages, {"face_centre": np.zeros((720, 1280), np.uint8)}, 13)  # not BGR
    assert "not a BGR image" in notes_of(ctx)["face_centre"]
    obs, note = face.observe("face_top", Frame("face_top", 0, 0, blank))
    assert obs is None and note == "face_top has no intrinsics in the rig"
    assert "face_left" in notes_of(run(stages, {"face_centre": blank}, 14))  # a camera missing from the set


def test_missing_or_wrong_model_fails_at_start_up_naming_file_and_hash(data_dir):
    link = data_dir / "models" / FACE_LANDMARKER.filename
    link.unlink()
    with pytest.raises(ModelError, match=rf"{FACE_LANDMARKER.filename}.*missing.*{FACE_LANDMARKER.sha256}"):
        build_perception_stages(default_rig())
    link.write_bytes(b"not a model")
    with pytest.raises(ModelError, match=rf"{link}.*expected {FACE_LANDMARKER.sha256}"):
        build_perception_stages(default_rig())
