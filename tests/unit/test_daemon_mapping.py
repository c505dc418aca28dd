"""The third stage thread: objects + map in ``stage-mapping``, their snapshot handed to attention.

Real synchronizer, capture threads and synthetic FaultDevice frames; the stages are probes that
record what they saw (and sleep or block), as in test_daemon_threads.py.
"""

from __future__ import annotations

import time

import numpy as np

from gazetable.core.types import Frame, FrameSet, TableObject
from gazetable.drivers.base import StreamInfo
from gazetable.service.daemon import Daemon
from gazetable.service.mapping import MapSnapshot, apply_snapshot
from gazetable.service.sdnotify import Notifier
from gazetable.service.stage import FrameContext
from tests.unit import test_daemon_threads as threads

PERIOD_NS = 33_333_333
STREAMS = [StreamInfo("face_centre", "face_cam", 64, 48, 30.0),
           StreamInfo("oak_table", "table_depth", 64, 48, 30.0, True)]


class Probe(threads.Probe):
    """The two-thread tests' probe; ``objects``/``map`` probes also fill what those stages do, and
    ``attention`` records the snapshot it was handed."""

    def __init__(self, name: str, *, sleep_s: float = 0.0) -> None:
        super().__init__(name, sleep_s=sleep_s)
        self.seen: list[tuple[int, list[str], object, object, int]] = []

    def process(self, frameset: FrameSet, ctx: FrameContext) -> None:
        if self.name == "objects":
            ctx.objects = [TableObject(f"obj{frameset.seq}", "cup", (0.0, 0.0, 30.0), (60.0, 60.0, 60.0),
                                       (0.5, 0.5), 60.0, frameset.t_ref_ns)]
        elif self.name == "map":
            ctx.map_points_mm = np.full((4, 3), float(frameset.seq))
        elif self.name == "attention":
            mapped = [o for o in ctx.objects if o.kind == "object"]  # before a snapshot: the rig's static targets
            self.seen.append((frameset.seq, [o.object_id for o in mapped], ctx.map_points_mm,
                              ctx.map_age_ms, frameset.t_ref_ns - mapped[0].last_seen_ns if mapped else 0))
        super().process(frameset, ctx)  # records, then sleeps or blocks as asked


def _daemon(tmp_path, stages, **kw) -> Daemon:
    return threads._daemon(tmp_path, stages, streams=STREAMS, **kw)


def _stages(*, map_sleep_s: float = 0.0) -> dict[str, Probe]:
    return {n: Probe(n, sleep_s=map_sleep_s if n == "map" else 0.0)
            for n in ("selector", "gaze", "objects", "map", "attention")}


def test_mapping_stages_run_in_their_own_thread_and_attention_gets_their_snapshot(tmp_path):
    p = _stages(map_sleep_s=0.15)  # a mapping burst far longer than a period
    daemon = _daemon(tmp_path, list(p.values()))
    daemon.run(duration_s=2.0)
    st = daemon.status()
    assert p["objects"].threads == p["map"].threads == {"stage-mapping"}
    assert p["gaze"].threads == p["attention"].threads == {"stage-analysis"}
    # the analysis thread never waited for the bursts: it ran on far more FrameSets than mapping did
    slot = st["mapping_slot"]
    assert slot["put"] == st["framesets"] == len(p["attention"].seqs)
    assert len(p["map"].seqs) == slot["put"] - slot["replaced"] and slot["replaced"] > 0
    assert p["objects"].seqs == p["map"].seqs == sorted(set(p["map"].seqs))
    mapped = set(p["map"].seqs)
    with_snap = [s for s in p["attention"].seen if s[1]]
    assert with_snap and len(with_snap) > len(mapped)  # one snapshot serves several FrameSets
    for seq, ids, pts, age_ms, behind_ns in with_snap:
        src = int(ids[0][3:])  # the FrameSet the snapshot was mapped from
        assert src in mapped and src <= seq and pts is not None and np.all(pts == src)
        assert age_ms == behind_ns / 1e6 and behind_ns >= 0  # its age: FrameSet time since it was mapped
    assert not [t for t in daemon.threads() if t.is_alive()]


def test_without_mapping_stages_there_is_no_third_thread(tmp_path):
    p = {n: Probe(n) for n in ("selector", "attention")}
    daemon = _daemon(tmp_path, list(p.values()))
    daemon.run(duration_s=0.8)
    assert [t.name for t in daemon.stage_threads.stage_threads] == ["stage-perception", "stage-analysis"]
    assert daemon.status()["mapping_slot"]["put"] == 0 and daemon.framesets > 0


def test_a_hang_in_the_mapping_thread_stops_the_watchdog(tmp_path, monkeypatch):
    sock, path = threads.notify_socket(tmp_path, monkeypatch)
    p = _stages()
    daemon = _daemon(tmp_path, list(p.values()), notifier=Notifier(socket_path=path))

    stage = p["objects"]
    try:
        daemon.start()
        assert threads.watchdog_pings(sock, 1.5) >= 3
        stage.hang.set()
        assert stage.hung.wait(5)
        threads.watchdog_pings(sock, 0.3)
        n_before = len(p["attention"].seqs)
        assert threads.watchdog_pings(sock, 1.5) == 0  # analysis keeps looping on the old snapshot, yet systemd hears nothing
        assert len(p["attention"].seqs) > n_before
        stage.hang.clear()
        stage.release.set()
        assert threads.watchdog_pings(sock, 1.5) >= 3
    finally:
        stage.release.set()
        daemon.stop()
        sock.close()
    assert not [t for t in daemon.threads() if t.is_alive()]


def _ctx(daemon: Daemon, seq: int, *, with_table: bool) -> FrameContext:
    img = np.zeros((48, 64, 3), np.uint8)
    t = 1_000_000_000 + seq * PERIOD_NS
    frames = {"face_centre": Frame("face_centre", seq, t, img)}
    if with_table:
        frames["oak_table"] = Frame("oak_table", seq, t, img, np.zeros((48, 64), np.uint16))
    fs = FrameSet(seq, t, frames, () if with_table else ("oak_table",))
    return FrameContext(frameset=fs, rig=daemon.rig)


def test_objects_of_the_snapshot_are_stale_while_the_table_depth_unit_is_missing(tmp_path):
    daemon = _daemon(tmp_path, list(_stages().values()))
    seen_ns = 1_000_000_000 + 10 * PERIOD_NS
    obj = TableObject("obj1", "cup", (0.0, 0.0, 30.0), (60.0, 60.0, 60.0), (0.5, 0.5), 60.0, seen_ns)
    robot = TableObject("robot", "robot", (0.0, 300.0, 0.0), (100.0, 100.0, 100.0), (0.5, 0.5), 100.0, seen_ns,
                        "robot")
    snapshot = MapSnapshot(t_ref_ns=seen_ns, objects=(obj, robot), map_points_mm=np.zeros((2, 3)),
                           published_ns=time.monotonic_ns())
    ok = _ctx(daemon, 11, with_table=True)
    apply_snapshot(ok, snapshot, table_depth_ids=["oak_table"])  # the mapping thread is a frame behind: the tracker's verdict stands
    assert [o.stale for o in ok.objects] == [False, False] and ok.map_age_ms > 0
    lost = _ctx(daemon, 12, with_table=False)
    apply_snapshot(lost, snapshot, table_depth_ids=["oak_table"])  # unit lost: frozen where last seen, flagged stale (static targets not)
    assert [(o.object_id, o.centroid_mm, o.stale) for o in lost.objects] == [
        ("obj1", obj.centroid_mm, True), ("robot", robot.centroid_mm, False)]
    assert snapshot.objects[0].stale is False  # the snapshot itself is never changed


class Timed(Probe):
    """A probe that also keeps, per FrameSet, when its ``process`` began and ended."""

    def __init__(self, name: str, *, sleep_s: float = 0.0) -> None:
        super().__init__(name, sleep_s=sleep_s)
        self.span_ns: dict[int, tuple[int, int]] = {}

    def process(self, frameset: FrameSet, ctx: FrameContext) -> None:
        t0 = time.monotonic_ns()
        super().process(frameset, ctx)
        self.span_ns[frameset.seq] = (t0, time.monotonic_ns())


def test_mapping_gets_a_frameset_only_once_its_attention_is_done(tmp_path):
    """So the 5 Hz bursts never start together with attention (they shared the GIL)."""
    p = {n: Timed(n, sleep_s=0.01 if n == "attention" else 0.0)
         for n in ("selector", "gaze", "objects", "map", "attention")}
    daemon = _daemon(tmp_path, list(p.values()))
    assert daemon.spec.map_after_analysis  # the default
    daemon.run(duration_s=1.5)
    mapped = p["objects"].span_ns
    assert len(mapped) > 10
    for seq, (start, _) in mapped.items():
        assert start >= p["attention"].span_ns[seq][1], seq
    for seq, ids, *_ in p["attention"].seen:
        if ids:
            assert int(ids[0][3:]) < seq  # attention sees the snapshot of an earlier FrameSet


def test_handed_over_before_attention_when_asked(tmp_path):
    p = {n: Timed(n, sleep_s=0.01 if n == "attention" else 0.0)
         for n in ("selector", "gaze", "objects", "map", "attention")}
    daemon = _daemon(tmp_path, list(p.values()), spec_options={"map_after_analysis": False})
    daemon.run(duration_s=1.5)
    early = [seq for seq, (start, _) in p["objects"].span_ns.items()
             if start < p["attention"].span_ns[seq][1]]
    assert len(early) > 0.8 * len(p["objects"].span_ns)  # mapping ran beside that FrameSet's attention
