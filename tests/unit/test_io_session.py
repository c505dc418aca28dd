"""Session folder: write, replay, and damaged folders (drivers/session_format.py, drivers/replay.py)."""

from __future__ import annotations

import json
import time

import numpy as np
import pytest

from gazetable.core.rig import default_rig
from gazetable.core.types import Frame
from gazetable.drivers.base import StreamInfo
from gazetable.drivers.fault import write_synthetic_session
from gazetable.drivers.replay import ReplayDevice
from gazetable.drivers.session_format import EndOfStream, SessionFormatError, SessionWriter, read_manifest

STREAMS = [StreamInfo("cam_a", "face_cam", 320, 240, 30.0),
           StreamInfo("oak_x", "child_depth", 160, 100, 30.0, has_depth=True)]


def _session(tmp_path, *, duration_s=0.5, codec="MJPG", jitter_ns=2_000_000):
    return write_synthetic_session(tmp_path / "s", streams=STREAMS, duration_s=duration_s, rig=default_rig(),
                                   codec=codec, jitter_ns=jitter_ns, seed=3)


def _drain(dev: ReplayDevice) -> list[Frame]:
    out: list[Frame] = []
    with pytest.raises(EndOfStream) as ei:
        while True:
            out += dev.read(1.0)
    return out, ei.value


def test_manifest_records_streams_rig_and_truth(tmp_path):
    m = read_manifest(_session(tmp_path))
    assert m.complete and m.has_truth
    assert [s.info for s in m.streams] == STREAMS
    assert m.stream("oak_x").depth == "oak_x.depth" and m.stream("cam_a").frame_count == 15
    assert set(m.rig.sensors) == set(default_rig().sensors)


@pytest.mark.parametrize("codec", ["MJPG", "FFV1"])
def test_replay_reproduces_recorded_timestamps_and_content(tmp_path, codec):
    path = _session(tmp_path, codec=codec)
    rec = {s: [json.loads(x) for x in (path / f"{s}.jsonl").read_text().splitlines()] for s in ("cam_a", "oak_x")}
    dev = ReplayDevice(path, realtime=False, timestamps="recorded")
    dev.open()
    frames, end = _drain(dev)
    assert "end of session" in str(end)
    for sid in rec:
        got = [f for f in frames if f.sensor_id == sid]
        assert [f.t_ns for f in got] == [r["t_ns"] for r in rec[sid]]
        assert [f.seq for f in got] == [r["seq"] for r in rec[sid]]
        assert [f.truth for f in got] == [r["truth"] for r in rec[sid]]
    depth = [f.depth_mm for f in frames if f.sensor_id == "oak_x"]
    assert all(d.dtype == np.uint16 and d.shape == (100, 160) for d in depth)
    assert depth[0][50, 5] == int(600 + 500 * 50 / 99) and depth[0][0, 5] == 0  # lossless PNG
    # frames come out in recorded time order across sensors
    ts = [f.t_ns for f in frames]
    assert ts == sorted(ts)
    # shifted stamps keep the recorded intervals exactly
    dev2 = ReplayDevice(path, realtime=False, start_ns=5_000)
    dev2.open()
    shifted, _ = _drain(dev2)
    t0 = min(ts)
    assert [f.t_ns for f in shifted] == [5_000 + t - t0 for t in ts]


def test_realtime_pacing_and_loop(tmp_path):
    path = _session(tmp_path, duration_s=0.3, jitter_ns=0)
    dev = ReplayDevice(path, realtime=True, loop=True, sensors=["cam_a"])
    dev.open()
    t_start = time.monotonic()
    got = []
    while len(got) < 15:  # 9 frames per lap: this crosses into the second lap
        got += dev.read(1.0)
    elapsed = time.monotonic() - t_start
    assert 0.35 < elapsed < 1.5
    stamps = np.array([f.t_ns for f in got])
    assert np.all(np.diff(stamps) > 0)
    assert abs(np.median(np.diff(stamps)) - 1e9 / 30) < 1e6
    assert {f.sensor_id for f in got} == {"cam_a"}


def test_truncated_index_plays_frames_before_then_names_file(tmp_path):
    path = _session(tmp_path)
    idx = path / "cam_a.jsonl"
    lines = idx.read_text().splitlines()
    idx.write_text("\n".join(lines[:6]) + "\n" + lines[6][:10])  # cut mid-line
    dev = ReplayDevice(path, realtime=False)
    dev.open()
    frames, err = _drain(dev)
    assert isinstance(err, SessionFormatError) and "cam_a.jsonl" in str(err) and "line 7" in str(err)
    assert len([f for f in frames if f.sensor_id == "cam_a"]) == 6


def test_corrupt_depth_png_names_file_after_earlier_frames(tmp_path):
    path = _session(tmp_path)
    (path / "oak_x.depth" / "000004.png").write_bytes(b"not a png")
    dev = ReplayDevice(path, realtime=False)
    dev.open()
    frames, err = _drain(dev)
    assert isinstance(err, SessionFormatError) and "000004.png" in str(err)
    assert len([f for f in frames if f.sensor_id == "oak_x"]) == 4


def test_short_video_names_file(tmp_path):
    path = _session(tmp_path)
    data = (path / "cam_a.avi").read_bytes()
    (path / "cam_a.avi").write_bytes(data[: len(data) // 2])
    dev = ReplayDevice(path, realtime=False, sensors=["cam_a"])
    try:
        dev.open()
        frames, err = _drain(dev)
        assert 0 < len(frames) < 15
    except SessionFormatError as e:  # a header-less file may not open at all: also named
        err = e
    assert isinstance(err, SessionFormatError) and "cam_a.avi" in str(err)


@pytest.mark.parametrize("damage, where", [
    (lambda p: (p / "manifest.json").unlink(), "manifest.json"),
    (lambda p: (p / "manifest.json").write_text("{"), "manifest.json"),
    (lambda p: (p / "manifest.json").write_text(json.dumps({"format": "other/9"})), "'format'"),
    (lambda p: (p / "cam_a.avi").unlink(), "cam_a.avi"),
    (lambda p: (p / "oak_x.jsonl").unlink(), "oak_x.jsonl"),
])
def test_broken_folder_fails_open_naming_file(tmp_path, damage, where):
    path = _session(tmp_path, duration_s=0.2)
    damage(path)
    with pytest.raises(SessionFormatError, match=where.replace(".", r"\.")):
        ReplayDevice(path, realtime=False).open()


def test_writer_rejects_bad_frames_and_nonempty_folder(tmp_path):
    w = SessionWriter(tmp_path / "w", rig=None, streams=STREAMS)
    img = np.zeros((240, 320, 3), np.uint8)
    w.write(Frame("cam_a", 0, 10, img))
    with pytest.raises(ValueError, match="cam_a.*not after"):
        w.write(Frame("cam_a", 1, 10, img))
    with pytest.raises(ValueError, match="unknown sensor 'nope'"):
        w.write(Frame("nope", 0, 20, img))
    with pytest.raises(ValueError, match="oak_x.*depth"):
        w.write(Frame("oak_x", 0, 20, np.zeros((100, 160, 3), np.uint8), None))
    with pytest.raises(ValueError, match="cam_a.*image"):
        w.write(Frame("cam_a", 2, 30, img[:100]))
    w.close()
    assert read_manifest(tmp_path / "w").stream("cam_a").frame_count == 1
    with pytest.raises(FileExistsError):
        SessionWriter(tmp_path / "w", rig=None, streams=STREAMS)


def test_realtime_replay_skips_overdue_frames_instead_of_lagging(tmp_path):
    path = _session(tmp_path, duration_s=1.0, jitter_ns=0)
    # the session "started" 0.5 s ago: a slow host must catch up, not deliver a backlog
    dev = ReplayDevice(path, realtime=True, sensors=["cam_a"], start_ns=time.monotonic_ns() - 500_000_000,
                       max_lag_s=0.1)
    dev.open()
    first = dev.read(1.0)[0]
    assert 0 <= time.monotonic_ns() - first.t_ns < 150_000_000
    assert 10 <= dev.skipped <= 14 and first.seq == dev.skipped
    assert dev.source_drops() == {"cam_a": dev.skipped}  # reported as the sensor's drops
    rest, _ = _drain(dev)
    assert [f.seq for f in rest] == list(range(first.seq + 1, 30))


def test_reopened_looping_replay_resumes_in_current_lap(tmp_path):
    path = _session(tmp_path, duration_s=0.3, jitter_ns=0)  # 9 frames: a lap of 0.3 s
    dev = ReplayDevice(path, realtime=True, loop=True, sensors=["cam_a"],
                       start_ns=time.monotonic_ns() - 750_000_000)  # 2.5 laps ago
    dev.open()
    f = dev.read(1.0)[0]
    assert abs(time.monotonic_ns() - f.t_ns) < 150_000_000
    assert f.seq >= 2 * 9  # seq keeps counting over laps


def test_frames_a_replay_skips_show_as_the_sensors_drops(tmp_path):
    from gazetable.drivers.capture import CaptureThread

    path = _session(tmp_path, duration_s=1.0, jitter_ns=0)
    dev = ReplayDevice(path, realtime=True, sensors=["cam_a"], start_ns=time.monotonic_ns() - 500_000_000,
                       max_lag_s=0.1)
    got: list[Frame] = []
    cap = CaptureThread(dev, got.append, stall_s=5.0)
    try:
        deadline = time.monotonic() + 5.0
        while not got and time.monotonic() < deadline:
            time.sleep(0.01)
        assert got, "no frame arrived"
        h = cap.health()["cam_a"]
    finally:
        cap.stop()
    assert dev.skipped >= 10
    assert h.drops >= dev.skipped  # skipped at the source counts as dropped, not silently lost


def test_a_looped_replay_keeps_every_sensor_a_period_apart_across_the_seam(tmp_path):
    """Sensors with different phases (free-running devices): the lap is each stream's own span
    plus a period, not the spread of the phases on top (that left every stream but the latest
    starting one a gap near two periods per lap: one incomplete FrameSet per lap)."""
    period = 33_333_333
    streams = [StreamInfo("cam_a", "face_cam", 32, 24, 30.0), StreamInfo("cam_b", "face_cam", 32, 24, 30.0)]
    offset = {"cam_a": 0, "cam_b": 27_000_000}  # cam_b runs 0.81 periods after cam_a
    img = np.zeros((24, 32, 3), np.uint8)
    with SessionWriter(tmp_path / "p", rig=default_rig(), streams=streams, codec="MJPG") as w:
        for k in range(9):
            for s in streams:
                w.write(Frame(s.sensor_id, k, 1_000_000_000 + k * period + offset[s.sensor_id], img))
    for sid in ("cam_a", "cam_b"):
        dev = ReplayDevice(tmp_path / "p", realtime=False, loop=True, sensors=[sid])
        dev.open()
        try:
            ts = [f.t_ns for _ in range(27) for f in dev.read(1.0)]  # three laps
        finally:
            dev.close()
        assert len(ts) == 27
        np.testing.assert_allclose(np.diff(ts), period, atol=2)  # seams included
