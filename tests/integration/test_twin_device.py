"""TwinDevice (five sensors, one scene clock, cues) and pre-rendered sessions that replay."""

from __future__ import annotations

import threading
from pathlib import Path

import numpy as np
import pytest

from gazetable.core.rig import default_rig
from gazetable.core.types import Cue
from gazetable.drivers.base import DeviceError
from gazetable.drivers.replay import ReplayDevice
from gazetable.drivers.session_format import EndOfStream
from gazetable.drivers.twin.device import TwinDevice
from gazetable.drivers.twin.scenario import parse_scenario
from gazetable.drivers.twin.session import load_id_buffer, render_session
from gazetable.drivers.twin.world import TwinWorld

RIG = default_rig()
CUE_TEXT = """name = "cue_test"
duration_s = 10.0
fps = 10.0

[cue_response]
mode = "{mode}"
delay_s = 0.5
hold_s = 2.0

[[objects]]
id = "red_box"
shape = "box"
size_mm = [60, 60, 60]
position_mm = [-250, -220]

[[script]]
look_at = "robot"
hold_s = 10.0
"""


def test_five_sensors_one_clock() -> None:
    dev = TwinDevice("demo", rig=RIG, seed=1, realtime=False)
    with dev:
        streams = {s.sensor_id: s for s in dev.streams()}
        assert set(streams) == set(RIG.sensors)
        assert (streams["face_centre"].width, streams["face_centre"].height) == (1280, 720)
        assert streams["oak_child"].has_depth and not streams["face_left"].has_depth
        a, b = dev.read(), dev.read()
    assert [f.sensor_id for f in a] == list(RIG.sensors)
    assert {f.seq for f in a} == {0} and {f.seq for f in b} == {1}
    assert {f.device_t_ns for f in b} == {int(1e9 / 30)}
    for fa, fb in zip(a, b):
        assert fb.t_ns - fa.t_ns == int(1e9 / 30)  # same latency per sensor, one period later
        assert fa.truth is not None and fa.truth["sensor_id"] == fa.sensor_id
        assert (fa.depth_mm is not None) == RIG.sensor(fa.sensor_id).has_depth
        assert fa.image.shape[:2] == (RIG.sensor(fa.sensor_id).camera.height, RIG.sensor(fa.sensor_id).camera.width)
    lat = {f.sensor_id: f.truth["latency_ns"] for f in a}
    assert len(set(lat.values())) > 1  # per-camera latency offsets are distinct
    assert {f.t_ns - lat[f.sensor_id] for f in a} == {a[0].t_ns - lat[a[0].sensor_id]}
    dev.close()  # twice is fine
    with pytest.raises(DeviceError, match="read before open"):
        dev.read()


@pytest.mark.parametrize("mode,expect", [("react", "red_box"), ("ignore", "robot")])
def test_handle_cue(mode: str, expect: str) -> None:
    sc = parse_scenario(CUE_TEXT.format(mode=mode), rig=RIG)
    dev = TwinDevice(sc, rig=RIG, realtime=False, sensor_ids=["face_centre"], with_ids=False)
    with dev:
        first = dev.read()[0]
        assert first.truth["looked_at"] == "robot"
        dev.handle_cue(Cue(t_ns=first.t_ns, who="robot", target_id="red_box", cue_id="c1"))
        looks = [dev.read()[0].truth for _ in range(9)]
    assert looks[2]["looked_at"] == "robot"  # 0.3 s after the cue: not yet
    assert looks[-1]["looked_at"] == expect  # 0.9 s after: reacted (or not)
    if mode == "react":
        assert looks[-1]["cue"]["cue_id"] == "c1"


def test_realtime_reads_in_another_thread() -> None:
    dev = TwinDevice("cue_reactive", rig=RIG, realtime=True, fps=10.0, sensor_ids=["oak_child"], with_ids=False)
    dev.open()
    got: list = []
    t = threading.Thread(target=lambda: got.extend(dev.read(timeout_s=2.0) + dev.read(timeout_s=2.0)))
    t.start()
    t.join(30)
    dev.close()
    assert len(got) == 2 and got[1].t_ns > got[0].t_ns and got[0].depth_mm.dtype == np.uint16


def test_bad_scenario_is_a_device_error() -> None:
    with pytest.raises(DeviceError, match="no scenario named"):
        TwinDevice("no_such", rig=RIG)


def test_render_session_replays_with_truth(tmp_path: Path) -> None:
    out = render_session("cue_reactive", tmp_path / "s", rig=RIG, seed=3, seconds=0.6, fps=5.0)
    rep = ReplayDevice(out, realtime=False)
    frames = []
    with rep:
        while True:
            try:
                got = rep.read()
            except EndOfStream:
                break
            if not got:
                break
            frames.extend(got)
    assert len(frames) == 3 * len(RIG.sensors)
    f = next(f for f in frames if f.sensor_id == "face_centre" and f.seq == 2)
    assert f.truth["looked_at"] == "robot" and f.truth["scenario"] == "cue_reactive"
    stored = load_id_buffer(out, f.truth)
    w = TwinWorld("cue_reactive", rig=RIG, seed=3, sensor_ids=["face_centre"])
    try:
        live = w.render(0.4)[0]
    finally:
        w.close()
    assert np.array_equal(stored, live.truth["id_buffer"])  # deterministic by seed
    # the video is MJPG: close to the live render, not bit-equal
    assert float(np.mean(np.abs(f.image.astype(int) - live.image.astype(int)))) < 4.0
    d = next(f for f in frames if f.sensor_id == "oak_table").depth_mm
    assert d.dtype == np.uint16 and (d > 0).mean() > 0.8


def test_cached_session_renders_once(tmp_path: Path) -> None:
    from gazetable.drivers.twin.session import cached_session
    a = cached_session("cue_reactive", rig=RIG, seed=1, seconds=0.2, fps=5.0, cache_dir=tmp_path)
    stamp = (a / "manifest.json").stat().st_mtime_ns
    b = cached_session("cue_reactive", rig=RIG, seed=1, seconds=0.2, fps=5.0, cache_dir=tmp_path)
    c = cached_session("cue_reactive", rig=RIG, seed=2, seconds=0.2, fps=5.0, cache_dir=tmp_path)
    assert a == b and (b / "manifest.json").stat().st_mtime_ns == stamp
    assert c != a and (c / ".complete").is_file()
    assert not list(tmp_path.glob(".*partial"))
