"""Fault device -> capture threads -> synchronizer: the thread survives, health reports it, the
synchronizer counts bad frames, the healthy device never stops, reconnects are prompt."""

from __future__ import annotations

import threading
import time

import numpy as np

from gazetable.core.rig import default_rig
from gazetable.drivers.base import StreamInfo
from gazetable.drivers.capture import CaptureThread, FrameQueue
from gazetable.drivers.fault import Fault, FaultDevice, write_synthetic_session
from gazetable.drivers.replay import ReplayDevice
from gazetable.service.synchronizer import Synchronizer

BAD = StreamInfo("bad_cam", "face_cam", 160, 120, 30.0)
GOOD = StreamInfo("good_cam", "face_cam", 160, 120, 30.0)
P = int(1e9 / 30)


def test_faults_through_capture_and_sync():
    faults = [Fault("raise", 10), Fault("bad_shape", 20, count=3), Fault("bad_dtype", 30),
              Fault("backwards", 40, count=2), Fault("stall", 50, duration_s=1.2),
              Fault("disconnect", 70, duration_s=0.6)]
    bad_dev = FaultDevice(streams=[BAD], faults=faults, device_id="bad")
    good_dev = FaultDevice(streams=[GOOD], device_id="good", seed=1)
    sync = Synchronizer(["good_cam", "bad_cam"], period_ns=P, streams={"good_cam": GOOD, "bad_cam": BAD})
    sets = []
    stop = threading.Event()

    def consume() -> None:
        while not stop.is_set():
            fs = sync.next(0.2)
            if fs is not None:
                sets.append((time.monotonic(), fs))

    consumer = threading.Thread(target=consume, name="consumer")
    consumer.start()
    threads = [CaptureThread(d, sync.push, stall_s=0.5) for d in (bad_dev, good_dev)]
    assert {t.name for t in threads} == {"capture-bad", "capture-good"}
    states: list[tuple[float, str]] = []
    up_at = None
    t_end = time.monotonic() + 12
    while time.monotonic() < t_end:
        h = threads[0].health()["bad_cam"]
        states.append((time.monotonic(), h.state))
        if bad_dev._down_until and up_at is None:
            up_at = bad_dev._down_until
        if up_at and bad_dev.opens >= 4 and h.state in ("ok", "degraded") and h.last_frame_age_s < 0.2 \
                and time.monotonic() > up_at + 0.3:
            break
        time.sleep(0.02)
    health = threads[0].health()["bad_cam"]
    good_health = threads[1].health()["good_cam"]
    for t in threads:
        t.stop()
    stop.set()
    consumer.join(2)
    assert all(not t.is_alive() for t in threads)

    seen = {s for _, s in states}
    assert {"stalled", "lost", "degraded"} <= seen, seen
    # raise, stall (watchdog reopen) and disconnect each end in a reconnect
    assert health.reconnects >= 3 and bad_dev.opens >= 4
    assert health.bad_frames == 6 and good_health.bad_frames == 0
    st = sync.stats()
    assert st["sensors"]["bad_cam"]["bad_frames"] == 6 and st["sensors"]["good_cam"]["bad_frames"] == 0
    # reconnect after the device came back: within 2 s (design: backoff cap 1 s; 3x the ~0.6 s typical)
    assert up_at is not None
    back = [ts for ts, fs in sets if ts > up_at and "bad_cam" in fs.frames]
    assert back and back[0] - up_at < 2.0
    # the healthy camera kept going through every fault (0.6-1.2 s outages): no gap of 0.5 s
    good_ts = np.array([ts for ts, fs in sets if "good_cam" in fs.frames])
    assert len(good_ts) > 60 and np.diff(good_ts).max() < 0.5
    assert good_health.state == "ok" and good_health.reconnects == 0 and good_health.fps > 15
    # FrameSets while bad_cam was down list it as missing
    assert any(fs.missing == ("bad_cam",) for _, fs in sets)


def test_replay_end_stops_thread_and_queue_drops_oldest(tmp_path):
    s = StreamInfo("cam", "face_cam", 64, 48, 30.0)
    path = write_synthetic_session(tmp_path / "s", streams=[s], duration_s=0.5, rig=default_rig())
    q = FrameQueue(maxlen=4)
    t = CaptureThread(ReplayDevice(path, realtime=False), q.put)
    t._thread.join(5)
    assert not t.is_alive() and t.ended
    h = t.health()["cam"]
    assert h.state == "lost" and "end of session" in h.message and h.reconnects == 0
    assert len(q) == 4 and q.dropped == 11 and h.drops == 11
    assert [q.get(0.1).seq for _ in range(4)] == [11, 12, 13, 14]
    assert q.get(0.01) is None


def test_missing_session_is_one_clear_state_not_a_retry_storm(tmp_path):
    t = CaptureThread(ReplayDevice(tmp_path / "nope"), lambda f: None)
    t._thread.join(3)
    h = t.health()
    assert not t.is_alive() and list(h) == ["replay:nope"]
    assert h["replay:nope"].state == "lost" and "does not exist" in h["replay:nope"].message


def test_stop_joins_quickly_while_device_is_down():
    dev = FaultDevice(streams=[GOOD], faults=[Fault("disconnect", 2, duration_s=30)], device_id="down")
    t = CaptureThread(dev, lambda f: None)
    time.sleep(0.5)
    assert t.health()["good_cam"].state == "lost"
    start = time.monotonic()
    t.stop()
    assert not t.is_alive() and time.monotonic() - start < 2.0


def _opens_and_frames(first_frame_s: float) -> tuple[int, int, set[str]]:
    """A device whose first frame comes 1.2 s after it opened, under a 0.4 s stall limit."""
    dev = FaultDevice(streams=[BAD], faults=[Fault("stall", 0, duration_s=1.2)], device_id="slow_start")
    got: list = []
    cap = CaptureThread(dev, got.append, stall_s=0.4, first_frame_s=first_frame_s)
    states = set()
    t_end = time.monotonic() + 2.5
    while time.monotonic() < t_end:
        states.add(cap.health()["bad_cam"].state)
        time.sleep(0.02)
    cap.stop()
    return dev.opens, len(got), states


def test_a_slow_first_frame_is_waited_for_not_reopened():
    opens, frames, states = _opens_and_frames(first_frame_s=3.0)
    assert opens == 1 and frames > 20  # one open; frames flowed once the device started
    assert "stalled" in states  # health says so meanwhile: nothing came for over stall_s
    # the same device with no first-frame grace is reopened before it ever delivers
    opens, frames, states = _opens_and_frames(first_frame_s=0.4)
    assert opens >= 2 and "stalled" in states
