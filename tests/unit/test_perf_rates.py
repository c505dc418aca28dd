"""Performance edits: objects/map at a lower rate, and the replay's raw depth cache."""

from __future__ import annotations

import numpy as np
import pytest

from gazetable.core.rig import default_rig
from gazetable.core.types import Frame, FrameSet
from gazetable.drivers.base import StreamInfo
from gazetable.drivers.fault import write_synthetic_session
from gazetable.drivers.replay import ReplayDevice
from gazetable.drivers.session_format import EndOfStream, SessionFormatError
from gazetable.service.attention import MapStage, ObjectsStage
from gazetable.service.stage import FrameContext

RIG = default_rig()
T0 = 5_000_000_000
MS = 1_000_000


def _depth_frames(t_ns: int, depth_mm: int) -> FrameSet:
    """Both depth units seeing a flat scene at ``depth_mm`` (a wall of points)."""
    frames = {}
    for spec in RIG.sensors.values():
        if spec.has_depth:
            h, w = spec.camera.height, spec.camera.width
            d = np.full((h, w), depth_mm, np.uint16)
            frames[spec.sensor_id] = Frame(spec.sensor_id, 0, t_ns, np.zeros((h, w, 3), np.uint8), d)
    return FrameSet(0, t_ns, frames)


def _map_points(stage: MapStage, t_ns: int, depth_mm: int) -> np.ndarray:
    ctx = FrameContext(frameset=_depth_frames(t_ns, depth_mm), rig=RIG)
    stage.process(ctx.frameset, ctx)
    return ctx.map_points_mm


def test_map_stage_every_frame_by_default_follows_the_scene() -> None:
    st = MapStage()
    a = _map_points(st, T0, 700)
    b = _map_points(st, T0 + 33 * MS, 500)
    assert a.size and b.size and not np.array_equal(a, b)


def test_map_stage_at_5_hz_reuses_points_within_the_period_then_updates() -> None:
    st = MapStage(period_s=0.2)
    a = _map_points(st, T0, 700)
    b = _map_points(st, T0 + 100 * MS, 500)  # within the period: the same map, not recomputed
    assert b is a
    c = _map_points(st, T0 + 210 * MS, 500)
    assert c is not a and not np.array_equal(a, c)
    d = _map_points(st, T0 - 10 * MS, 700)  # time going back (a new replay lap) updates at once
    assert d is not c


def test_objects_stage_at_5_hz_segments_only_when_due_and_always_reports_targets() -> None:
    st = ObjectsStage(period_s=0.2)
    updates = []
    for k in range(12):  # 12 frames at 30 Hz = 0.367 s: updates at 0 and 0.2 s
        t = T0 + int(k * 1e9 / 30)
        ctx = FrameContext(frameset=_depth_frames(t, 800), rig=RIG)
        before = st._last_update_ns
        st.process(ctx.frameset, ctx)
        updates.append(st._last_update_ns != before)
        assert {"robot", "therapist"} <= {o.object_id for o in ctx.objects}
    assert [i for i, u in enumerate(updates) if u] == [0, 6]


STREAMS = [StreamInfo("oak_x", "child_depth", 160, 100, 30.0, has_depth=True)]


def _drain(dev: ReplayDevice) -> tuple[list[Frame], Exception]:
    out: list[Frame] = []
    with pytest.raises((EndOfStream, SessionFormatError)) as ei:
        while True:
            out += dev.read(1.0)
    return out, ei.value


def test_depth_cache_plays_the_same_depth_as_the_pngs(tmp_path) -> None:
    path = write_synthetic_session(tmp_path / "s", streams=STREAMS, duration_s=0.3, rig=RIG, seed=4)
    ref = ReplayDevice(path, realtime=False)
    ref.open()
    want, _ = _drain(ref)
    dev = ReplayDevice(path, realtime=False, depth_cache=True)
    dev.open()
    got, end = _drain(dev)
    assert isinstance(end, EndOfStream)
    assert (path / ".oak_x.depth.u16").stat().st_size == len(want) * 160 * 100 * 2
    assert len(got) == len(want) == 9
    for a, b in zip(want, got):
        assert b.depth_mm.dtype == np.uint16 and b.depth_mm.flags.writeable
        np.testing.assert_array_equal(a.depth_mm, b.depth_mm)


def test_depth_cache_stops_at_a_broken_png_which_still_names_the_file(tmp_path) -> None:
    path = write_synthetic_session(tmp_path / "s", streams=STREAMS, duration_s=0.3, rig=RIG, seed=4)
    (path / "oak_x.depth" / "000005.png").write_bytes(b"not a png")
    dev = ReplayDevice(path, realtime=False, depth_cache=True)
    dev.open()
    frames, err = _drain(dev)
    assert isinstance(err, SessionFormatError) and "000005.png" in str(err)
    assert len(frames) == 5
    assert (path / ".oak_x.depth.u16").stat().st_size == 5 * 160 * 100 * 2


def _saliency(stage, t_ns: int, image: np.ndarray) -> np.ndarray:
    fs = _depth_frames(t_ns, 800)
    table = next(s for s in RIG.sensors.values() if s.role == "table_depth").sensor_id
    fs.frames[table] = Frame(table, 0, t_ns, image, fs.frames[table].depth_mm)
    ctx = FrameContext(frameset=fs, rig=RIG)
    stage.process(fs, ctx)
    return ctx.saliency.image


def test_saliency_at_5_hz_is_reused_within_the_period() -> None:
    from gazetable.service.attention.saliency_stage import SaliencyStage

    rng = np.random.default_rng(1)
    spec = next(s for s in RIG.sensors.values() if s.role == "table_depth")
    img_a = rng.integers(0, 255, (spec.camera.height, spec.camera.width, 3), dtype=np.uint8)
    img_b = np.zeros_like(img_a)
    img_b[100:200, 100:300] = 255
    every = SaliencyStage(period_s=0.0)
    a = _saliency(every, T0, img_a)
    assert _saliency(every, T0 + 33 * MS, img_b) is not a
    slow = SaliencyStage(period_s=0.2)
    a = _saliency(slow, T0, img_a)
    assert _saliency(slow, T0 + 100 * MS, img_b) is a
    c = _saliency(slow, T0 + 210 * MS, img_b)
    assert c is not a and not np.allclose(a, c)
