"""FaultDevice: each fault does what it says, wrapping a real device or making frames itself."""

from __future__ import annotations

import time

import numpy as np
import pytest

from gazetable.drivers.base import DeviceError, StreamInfo
from gazetable.drivers.fault import Fault, FaultDevice, SyntheticScene, write_synthetic_session
from gazetable.drivers.replay import ReplayDevice

S = StreamInfo("cam", "face_cam", 96, 64, 30.0)
D = StreamInfo("oak", "child_depth", 96, 64, 30.0, has_depth=True)


def test_wrapping_a_replay_injects_faults_in_order(tmp_path):
    path = write_synthetic_session(tmp_path / "s", streams=[S], duration_s=0.5)
    dev = FaultDevice(ReplayDevice(path, realtime=False),
                      faults=[Fault("bad_shape", 1), Fault("bad_dtype", 2), Fault("backwards", 3, jump_ns=10**9),
                              Fault("raise", 4)], realtime=False)
    dev.open()
    f0, f1, f2, f3 = (dev.read(0.5)[0] for _ in range(4))
    assert f0.image.shape == (64, 96, 3) and f1.image.shape == (32, 96, 3)
    assert f2.image.dtype == np.float32 and f3.t_ns < f2.t_ns
    with pytest.raises(DeviceError, match="injected"):
        dev.read(0.5)
    f4 = dev.read(0.5)[0]  # still open: the next frame follows
    assert f4.seq == f3.seq + 1 and f4.image.dtype == np.uint8 and f4.t_ns > f2.t_ns
    assert dev.streams() == [S]


def test_disconnect_refuses_open_for_its_duration_then_returns():
    dev = FaultDevice(streams=[S], faults=[Fault("disconnect", 1, duration_s=0.3)], realtime=False)
    dev.open()
    dev.read(0.1)
    with pytest.raises(DeviceError, match="disconnected"):
        dev.read(0.1)
    with pytest.raises(DeviceError, match="disconnected"):
        dev.open()
    time.sleep(0.35)
    dev.open()
    assert dev.read(0.1)[0].seq == 1 and dev.opens == 2


def test_stall_returns_nothing_within_timeout():
    dev = FaultDevice(streams=[S], faults=[Fault("stall", 0, duration_s=0.4)], realtime=False)
    dev.open()
    start = time.monotonic()
    assert dev.read(0.1) == []
    assert time.monotonic() - start < 0.3
    while dev.read(0.1) == []:
        pass
    assert time.monotonic() - start >= 0.35


def test_synthetic_frames_paced_move_and_carry_depth():
    dev = FaultDevice(streams=[S, D], realtime=True)
    dev.open()
    reads = [dev.read(1.0) for _ in range(6)]
    stamps = np.array([r[0].t_ns for r in reads])
    assert abs(np.median(np.diff(stamps)) - 1e9 / 30) < 5e6
    assert all(len(r) == 2 and r[0].t_ns == r[1].t_ns for r in reads)
    a, b = reads[0][0].image, reads[5][0].image
    assert np.abs(a.astype(int) - b).mean() > 5  # content moves
    d = reads[0][1].depth_mm
    assert d.dtype == np.uint16 and d[:4].max() == 0 and d.max() <= 1100
    assert set(np.unique(d[10:])) - set(range(600, 1101)) == {450}  # table plane plus the moving object


def test_scene_is_deterministic_per_seed():
    a, _ = SyntheticScene([S], seed=4).render(S, 7)
    b, _ = SyntheticScene([S], seed=4).render(S, 7)
    c, _ = SyntheticScene([S], seed=5).render(S, 7)
    assert np.array_equal(a, b) and not np.array_equal(a, c)
    with pytest.raises(ValueError):
        FaultDevice()
