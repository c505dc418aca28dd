"""The two-thread frame loop: the latest-FrameSet handoff, drops counted, order kept, hangs seen.

Real synchronizer, capture threads and synthetic FaultDevice frames; the only stand-ins are the
stages (probes that record what they saw, sleep, or block) and a notify socket in a temp dir.
"""

from __future__ import annotations

import socket
import threading
import time

import numpy as np
import pytest

from gazetable.core.types import Frame, FrameSet
from gazetable.drivers.base import StreamInfo
from gazetable.drivers.fault import FaultDevice
from gazetable.service.config import Config
from gazetable.service.daemon import Daemon
from gazetable.service.handoff import Heartbeats, LatestSlot
from gazetable.service.pipeline_spec import ANALYSIS, MAPPING, PERCEPTION, PipelineSpec, StageSpec
from gazetable.service.sdnotify import Notifier
from gazetable.service.stage import FrameContext
from gazetable.service.synchronizer import Synchronizer

PERIOD_NS = 33_333_333
STREAMS = [StreamInfo("face_centre", "face_cam", 64, 48, 30.0), StreamInfo("oak_child", "child_depth", 64, 48, 30.0)]


def test_latest_slot_hands_out_the_newest_and_counts_the_replaced():
    slot: LatestSlot[int] = LatestSlot()
    assert slot.take(0.01) is None
    assert slot.put(1) is False and slot.put(2) is True and slot.put(3) is True
    assert slot.take(0.01) == 3 and slot.take(0.01) is None
    slot.put(4)
    slot.close()
    assert not slot.closed  # closed, but the last item is still handed out
    assert slot.take(0.01) == 4 and slot.closed and slot.take(5.0) is None  # closed and empty: at once
    assert slot.stats() == {"put": 4, "taken": 2, "replaced": 2, "pending": 0}


def test_deeper_slot_keeps_the_newest_few_in_order():
    slot: LatestSlot[int] = LatestSlot(depth=2)
    assert [slot.put(i) for i in range(5)] == [False, False, True, True, True]
    assert [slot.take(0.01) for _ in range(3)] == [3, 4, None]
    assert slot.stats()["replaced"] == 3
    with pytest.raises(ValueError):
        LatestSlot(depth=0)


def test_latest_slot_wakes_a_waiting_consumer():
    slot: LatestSlot[str] = LatestSlot()
    got: list[str | None] = []
    t = threading.Thread(target=lambda: got.append(slot.take(10.0)))
    t.start()
    slot.put("x")
    t.join(10.0)
    assert got == ["x"]


def test_heartbeats_fresh_only_while_every_thread_beats():
    hb = Heartbeats(("a", "b"), stale_s=0.05)
    assert hb.fresh()
    time.sleep(0.08)
    hb.beat("a")
    assert not hb.fresh() and hb.ages_s()["b"] > hb.ages_s()["a"]
    hb.beat("b")
    assert hb.fresh()


def _frame(sid: str, i: int) -> Frame:
    return Frame(sid, i, 1_000_000_000 + i * PERIOD_NS, np.zeros((48, 64, 3), np.uint8), None, None, i)


def test_next_latest_skips_the_backlog_to_the_newest_complete_frameset():
    sync = Synchronizer(["a", "b"], period_ns=PERIOD_NS, buffer_len=16)
    for i in range(10):  # a consumer that fell 10 FrameSets behind
        sync.push(_frame("a", i))
        sync.push(_frame("b", i))
    fs = sync.next_latest(timeout_s=1.0)
    assert fs is not None and not fs.missing
    # the newest decidable tick: frame 9 may still get a closer neighbour, so 8 or 9
    assert fs.frames["a"].seq in (8, 9) and fs.frames["b"].seq == fs.frames["a"].seq
    st = sync.stats()
    assert st["superseded"] == fs.frames["a"].seq and st["framesets"] == fs.frames["a"].seq + 1
    sync.push(_frame("a", 10))
    sync.push(_frame("b", 10))
    nxt = sync.next_latest(timeout_s=1.0)
    assert nxt is not None and nxt.seq > fs.seq and nxt.frames["a"].seq > fs.frames["a"].seq  # in order


def test_next_latest_with_a_backlog_hands_out_the_newest_two_in_order():
    sync = Synchronizer(["a", "b"], period_ns=PERIOD_NS, buffer_len=16)
    for i in range(10):
        sync.push(_frame("a", i))
        sync.push(_frame("b", i))
    first = sync.next_latest(timeout_s=1.0, backlog=1)
    second = sync.next_latest(timeout_s=1.0, backlog=1)
    assert first is not None and second is not None and second.seq == first.seq + 1
    assert second.frames["a"].seq == first.frames["a"].seq + 1 and second.frames["a"].seq in (8, 9)
    st = sync.stats()
    assert st["superseded"] == first.seq and st["framesets"] == second.seq + 1  # every tick accounted for


class Probe:
    """A stage that records the FrameSets it saw, optionally sleeping or blocking in ``process``."""

    def __init__(self, name: str, *, sleep_s: float = 0.0) -> None:
        self.name = name
        self.sleep_s = sleep_s
        self.seqs: list[int] = []
        self.threads: set[str] = set()
        self.hang, self.release, self.hung = threading.Event(), threading.Event(), threading.Event()

    def process(self, frameset: FrameSet, ctx: FrameContext) -> None:
        self.seqs.append(frameset.seq)
        self.threads.add(threading.current_thread().name)
        ctx.stamps_ns[f"seq:{self.name}"] = frameset.seq
        if self.sleep_s:
            time.sleep(self.sleep_s)
        if self.hang.is_set():
            self.hung.set()
            self.release.wait(30)

    def close(self) -> None:
        self.release.set()


# probes stand in for the table's stages of their name: that stage's thread and (some of) its fields
_THREAD = {"selector": PERCEPTION, "gaze": ANALYSIS, "objects": MAPPING, "map": MAPPING, "attention": ANALYSIS}
_WRITES = {"objects": ("objects",), "map": ("map_points_mm",)}
_MAY_READ = {"attention": ("objects", "map_points_mm")}


def probe_spec(stages: list, **options) -> PipelineSpec:
    return PipelineSpec(tuple(StageSpec(p, _THREAD[p.name], writes=_WRITES.get(p.name, ()),
                                        may_read=_MAY_READ.get(p.name, ())) for p in stages), **options)


def _daemon(tmp_path, stages, *, streams: list[StreamInfo] = STREAMS, spec_options: dict | None = None,
            **kw) -> Daemon:
    """A daemon on synthetic realtime FaultDevices, one per stream, with ``stages`` and no store."""
    devices = [FaultDevice(streams=[s], realtime=True, device_id=f"synthetic:{s.sensor_id}", seed=i)
               for i, s in enumerate(streams)]
    return Daemon(Config(data_dir=tmp_path / "d"), devices=devices, spec=probe_spec(stages, **(spec_options or {})),
                  store=None, sensor_ids=[s.sensor_id for s in streams], period_ns=PERIOD_NS, **kw)


def test_two_threads_keep_order_and_count_every_drop(tmp_path):
    fast, slow = Probe("selector"), Probe("attention", sleep_s=0.1)  # analysis far slower than 30 Hz
    seen: list[tuple[int, object]] = []
    daemon = _daemon(tmp_path, [fast, slow], on_frameset=lambda ctx: seen.append((ctx.frameset.seq,
                                                                                  ctx.stamps_ns.get("seq:selector"))))
    daemon.run(duration_s=2.0)
    st = daemon.status()
    assert fast.threads == {"stage-perception"} and slow.threads == {"stage-analysis"}
    assert [s for s, _ in seen] == slow.seqs and all(s == g for s, g in seen)  # perception's result rides along
    assert slow.seqs == sorted(set(slow.seqs))  # strictly increasing: newest first never reorders
    assert fast.seqs == sorted(set(fast.seqs)) and len(fast.seqs) > len(slow.seqs)
    h = st["handoff"]
    # every perceived context was either analysed or replaced (counted), none lost silently
    assert st["perceived"] == len(fast.seqs) == h["put"] == st["framesets"] + h["replaced"] + h["pending"]
    assert h["replaced"] > 0 and st["framesets"] == len(slow.seqs)
    # FrameSets the perception thread skipped are counted by the synchronizer
    sync = st["sync"]
    assert sync["framesets"] == st["perceived"] + sync["superseded"] + sync["pending"]
    assert not [t for t in daemon.threads() if t.is_alive()]


def notify_socket(tmp_path, monkeypatch) -> tuple[socket.socket, str]:
    """A real unix datagram socket standing in for systemd's notify socket, WATCHDOG_USEC 0.2 s
    (a ping every 0.1 s); returns the socket and its path for ``Notifier(socket_path=...)``."""
    path = str(tmp_path / "notify.sock")
    sock = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
    sock.bind(path)
    monkeypatch.setenv("WATCHDOG_USEC", "200000")
    return sock, path


def watchdog_pings(sock: socket.socket, seconds: float) -> int:
    """WATCHDOG=1 datagrams received on ``sock`` within ``seconds``."""
    n, end = 0, time.monotonic() + seconds
    while (left := end - time.monotonic()) > 0:
        sock.settimeout(left)
        try:
            n += sock.recv(4096) == b"WATCHDOG=1"
        except socket.timeout:
            break
    return n


@pytest.mark.parametrize("half", ["selector", "attention"])
def test_a_hang_in_either_thread_stops_the_watchdog(tmp_path, monkeypatch, half):
    sock, path = notify_socket(tmp_path, monkeypatch)
    probes = {"selector": Probe("selector"), "attention": Probe("attention")}
    daemon = _daemon(tmp_path, list(probes.values()), notifier=Notifier(socket_path=path))

    stage = probes[half]
    try:
        daemon.start()
        assert watchdog_pings(sock, 1.5) >= 3
        stage.hang.set()
        assert stage.hung.wait(5)
        watchdog_pings(sock, 0.3)  # a ping sent just before the stage blocked may still be queued
        assert watchdog_pings(sock, 1.5) == 0  # the other thread keeps looping, yet systemd hears nothing
        other = probes["attention" if half == "selector" else "selector"]
        if half == "attention":  # the perception thread ran on meanwhile, its results replaced
            assert len(other.seqs) > len(stage.seqs)
        stage.hang.clear()
        stage.release.set()
        assert watchdog_pings(sock, 1.5) >= 3  # released: pings again
    finally:
        stage.release.set()
        daemon.stop()
        sock.close()
    assert not [t for t in daemon.threads() if t.is_alive()]


@pytest.mark.parametrize("half", ["selector", "attention"])
def test_stop_leaves_a_stage_open_while_its_thread_is_still_inside_it(tmp_path, half):
    # Closing a stage under its own thread (a MediaPipe graph mid-call) can crash or hang: stop()
    # returns on time, closes the other thread's stages and leaves the stuck thread's open.
    probes = {"selector": Probe("selector"), "attention": Probe("attention")}
    daemon = _daemon(tmp_path, list(probes.values()), stop_timeout_s=0.5)
    stage, other = probes[half], probes["attention" if half == "selector" else "selector"]
    try:
        daemon.start()
        stage.hang.set()
        assert stage.hung.wait(5)
        t0 = time.monotonic()
        daemon.stop()
        took = time.monotonic() - t0
        assert took < 3 * 0.5 + 1.0, took  # the join timeout, not the stuck call, bounds the stop
        assert not stage.release.is_set()  # its close() (which would release it) was not called
        assert other.release.is_set()  # the finished thread's stage was closed
    finally:
        stage.release.set()
    name = "stage-perception" if half == "selector" else "stage-analysis"
    for t in daemon.threads():
        if t.name == name:
            t.join(5)
    assert not [t for t in daemon.threads() if t.is_alive()]
