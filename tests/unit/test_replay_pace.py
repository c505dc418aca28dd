"""A replay paced by its consumer (drivers/pace.py): frames wait for the consumer, a wait is no
stall for the capture thread, and a consumer that stops making progress is not waited for."""

from __future__ import annotations

import threading
import time

import pytest

from gazetable.core.rig import default_rig
from gazetable.drivers.base import StreamInfo
from gazetable.drivers.capture import CaptureThread, FrameQueue
from gazetable.drivers.fault import write_synthetic_session
from gazetable.drivers.pace import ConsumerPace
from gazetable.drivers.replay import ReplayDevice

P = 33_333_333
STREAMS = [StreamInfo("cam_a", "face_cam", 160, 120, 30.0)]


def test_pace_lets_frames_go_only_within_the_lead_of_the_consumer() -> None:
    pace = ConsumerPace(lead_ns=2 * P)
    assert pace.wait(1_000, 0.01)  # the first frame always goes
    assert pace.wait(1_000 + 2 * P, 0.01)
    assert not pace.wait(1_000 + 3 * P, 0.05) and pace.holding
    threading.Timer(0.05, pace.done, args=(1_000 + P,)).start()
    t0 = time.monotonic()
    assert pace.wait(1_000 + 3 * P, 2.0) and not pace.holding
    assert 0.03 < time.monotonic() - t0 < 1.5


def test_pace_stops_waiting_for_a_consumer_that_makes_no_progress() -> None:
    pace = ConsumerPace(lead_ns=P, give_up_s=0.1)
    assert pace.wait(0, 0.01)
    time.sleep(0.15)
    assert pace.wait(10 * P, 0.01) and pace.gave_up == 1
    with pytest.raises(ValueError):
        ConsumerPace(lead_ns=0)


def test_paced_replay_delivers_every_frame_and_its_waits_are_no_stall(tmp_path) -> None:
    path = write_synthetic_session(tmp_path / "s", streams=STREAMS, duration_s=1.0, rig=default_rig(), seed=1)
    pace = ConsumerPace(lead_ns=2 * P)
    q = FrameQueue(maxlen=64)
    cap = CaptureThread(ReplayDevice(path, realtime=False, pace=pace), q.put, stall_s=0.2)
    got = []
    try:
        deadline = time.monotonic() + 10
        while len(got) < 30 and time.monotonic() < deadline:
            f = q.get(timeout_s=0.5)
            if f is None:
                continue
            got.append(f)
            if len(got) in (3, 20):
                time.sleep(0.6)  # a slow consumer: three stall periods without a frame
            pace.done(f.t_ns)
        health = cap.health()["cam_a"]
    finally:
        cap.stop()
    assert [f.seq for f in got] == list(range(30))  # in order, none lost, the replay never reopened
    assert health.reconnects == 0
