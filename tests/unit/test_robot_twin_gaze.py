"""The cue-aware live twin with perception bypassed (gazetable/cli/twin_gaze.py)."""

import numpy as np
import pytest

from gazetable.cli.twin_gaze import TruthTap, TwinGazeStage
from gazetable.core.rig import default_rig
from gazetable.core.types import Cue, FrameSet
from gazetable.drivers.twin.device import TwinDevice
from gazetable.service.stage import FrameContext

SENSOR = "oak_child"


@pytest.fixture(scope="module")
def rig():
    return default_rig()


def _frameset(frames):
    return FrameSet(frames[0].seq, frames[0].t_ns, {f.sensor_id: f for f in frames})


def test_bad_options_name_the_flag(rig):
    with pytest.raises(ValueError, match="needs a twin device"):
        TwinGazeStage([], rig=rig)
    tap = TruthTap(TwinDevice("cue_reactive", rig=rig, realtime=False, sensor_ids=[SENSOR]))
    with pytest.raises(ValueError, match="--gaze-noise"):
        TwinGazeStage([tap], rig=rig, noise_scale=-1.0)


def test_gaze_is_the_twins_truth_and_a_cue_turns_the_child(rig):
    twin = TwinDevice("cue_reactive", rig=rig, realtime=False, sensor_ids=[SENSOR])
    tap = TruthTap(twin)
    exact = TwinGazeStage([tap], rig=rig, noise_scale=0.0)
    noisy = TwinGazeStage([tap], rig=rig, noise_scale=1.0, seed=3)
    tap.open()
    try:
        frames = tap.read()
        assert frames[0].truth is not None  # passed through unchanged
        fs = _frameset(frames).without_truth()  # as the runner hands it to stages
        ctx = FrameContext(fs, rig)
        exact.process(fs, ctx)
        truth = frames[0].truth["gaze"]
        assert np.allclose(ctx.gaze.direction, truth["direction"]) and np.allclose(ctx.gaze.origin_mm, truth["origin_mm"])
        ids = {o.object_id for o in ctx.objects}
        assert {"red_box", "yellow_cup", "blue_ball", "robot", "therapist"} <= ids
        red = next(o for o in ctx.objects if o.object_id == "red_box")
        blue = next(o for o in ctx.objects if o.object_id == "blue_ball")
        assert red.label == "red box" and red.mean_uv[1] > 0.1 and blue.mean_uv[0] > 0.1  # red: V, blue: U
        angles = []
        for _ in range(200):  # the same truth with the seed-002 error: spread of several degrees
            nctx = FrameContext(fs, rig)
            noisy.process(fs, nctx)
            angles.append(np.degrees(np.arccos(np.clip(np.dot(nctx.gaze.direction, truth["direction"]), -1, 1))))
        assert 2.0 < float(np.median(angles)) < 20.0
        # A live cue: 0.8 s later (+ the saccade) the child looks at the red box.
        tap.handle_cue(Cue(0, "robot", "red_box", "c1"))
        looked = []
        for _ in range(40):  # 40 frames at 30 fps
            looked.append(tap.read()[0].truth["looked_at"])
        assert looked[:20] == ["robot"] * 20 and looked[-5:] == ["red_box"] * 5
    finally:
        tap.close()


def test_frames_without_truth_give_no_gaze(rig):
    twin = TwinDevice("cue_reactive", rig=rig, realtime=False, sensor_ids=[SENSOR])
    stage = TwinGazeStage([TruthTap(twin)], rig=rig)
    twin.open()
    try:
        fs = _frameset(twin.read())  # read past the tap: it never saw these frames
        ctx = FrameContext(fs, rig)
        stage.process(fs, ctx)
        assert ctx.gaze is None and stage.frames_without_truth == 1
        assert {o.object_id for o in ctx.objects} == {"robot", "therapist"}
    finally:
        twin.close()
