"""A gaze session (DREAM import) as a device: one blank frame per ray, rays handed to the gaze
stage by frame, the recorded timeline kept, and no ray lost when played as fast as possible.
Also: a fault device misbehaves on demand."""

from __future__ import annotations

import json
import threading
import time
from pathlib import Path

import pytest

from gazetable.cli.gaze_replay import GazeSessionStage
from gazetable.core.rig import default_rig
from gazetable.core.types import FrameSet, GazeRay
from gazetable.drivers.base import DeviceError, StreamInfo
from gazetable.drivers.dream_session import FORMAT
from gazetable.drivers.fault import FaultDevice
from gazetable.drivers.gaze_replay import FAST_SLACK, GazeSessionDevice, is_gaze_session
from gazetable.drivers.session_format import EndOfStream
from gazetable.service.stage import FrameContext

PERIOD_NS = 40_000_000


def _session(path: Path, n: int = 20) -> Path:
    path.mkdir()
    with (path / "gaze.jsonl").open("w") as f:
        for i in range(n):
            src = "none" if i == 3 else "face"
            f.write(json.dumps(GazeRay(i * PERIOD_NS, (-650.0, 0.0, 300.0), (1.0, 0.0, -0.01 * i), 0.9, "dream",
                                       src).to_dict()) + "\n")
    (path / "manifest.json").write_text(json.dumps({
        "format": FORMAT, "created": "2026-12-22T00:00:00+00:00", "frames": n, "frame_rate": 25.0,
        "T_table_source": {"R": [[1, 0, 0], [0, 1, 0], [0, 0, 1]], "t_mm": [0, 0, 0]},
        "source": {"format": "dream"}, "meta": {"participant": {"id": 5}}}))
    return path


def test_frames_carry_the_rays_on_the_recorded_timeline(tmp_path):
    dev = GazeSessionDevice(_session(tmp_path / "g"), sensor_id="oak_child", realtime=False)
    assert is_gaze_session(tmp_path / "g") and not is_gaze_session(tmp_path)
    assert dev.streams() == [StreamInfo("oak_child", "child_depth", 8, 8, 25.0, False)]
    dev.open()
    stage = GazeSessionStage([dev])
    rig = default_rig()
    seen = []
    with pytest.raises(EndOfStream):
        while True:
            (f,) = dev.read(1.0)
            ctx = FrameContext(FrameSet(f.seq, f.t_ns, {"oak_child": f}), rig)
            stage.process(ctx.frameset, ctx)
            seen.append((f.seq, f.t_ns, ctx.gaze))
    assert [s for s, _, _ in seen] == list(range(20))
    t0 = seen[0][1]
    assert [t - t0 for _, t, _ in seen] == [i * PERIOD_NS for i in range(20)]
    assert seen[3][2] is None and seen[4][2].t_ns == seen[4][1] and seen[4][2].sensor_id == "oak_child"
    assert {o.object_id for o in ctx.objects} == {"robot", "therapist"}  # the rig's targets only


def test_as_fast_as_possible_waits_for_the_pipeline_to_take_rays(tmp_path):
    dev = GazeSessionDevice(_session(tmp_path / "g"), sensor_id="oak_child", realtime=False)
    dev.open()
    frames = [dev.read(0.05) for _ in range(FAST_SLACK + 1)]
    assert [len(f) for f in frames] == [1] * FAST_SLACK + [0]  # FAST_SLACK ahead of the pipeline, then it waits
    later = threading.Timer(0.1, lambda: dev.ray(frames[0][0].seq))
    later.start()
    t = time.monotonic()
    assert len(dev.read(2.0)) == 1 and time.monotonic() - t < 1.5  # released when the pipeline took one
    later.join()


def test_a_broken_gaze_session_is_a_device_error_naming_the_file(tmp_path):
    p = _session(tmp_path / "g")
    (p / "gaze.jsonl").write_text('{"not": "a ray"}\n')
    with pytest.raises(DeviceError, match="gaze.jsonl:1"):
        GazeSessionDevice(p, sensor_id="oak_child")


def test_fault_device_unplugs_on_demand():
    info = StreamInfo("cam", "face_cam", 32, 24, 100.0)
    dev = FaultDevice(streams=[info], realtime=False)
    dev.open()
    assert dev.read(0.1)
    dev.inject("disconnect", duration_s=0.3)
    with pytest.raises(DeviceError, match="disconnected"):
        dev.read(0.1)
    with pytest.raises(DeviceError):
        dev.open()  # still unplugged
    time.sleep(0.35)
    dev.open()
    assert dev.read(0.1)
