"""The bus sender (service/bus/sender.py): a stalled link never holds up the frame loop, per-frame
messages drop the oldest and count it, episodes / objects / health / markers are never dropped.

The stages are small stand-ins (no perception); the bus stands in for a Zenoh link whose
BLOCK-mode put waits while the link is congested (``stall``), as ``TableBus``'s does.
"""

from __future__ import annotations

import logging
import threading
import time

import numpy as np

from gazetable.core.rig import default_rig
from gazetable.core.types import AttentionEstimate, Episode, Frame, FrameSet, GazeRay, Marker, SensorHealth, TableObject
from gazetable.service.bus import BusSender, BusStage
from gazetable.service.pipeline_spec import start_workers
from gazetable.service.stage import FrameContext

FRAMES = 60
FRAME_GAP_S = 0.002


class CongestedBus:
    """Records what is published; while ``stall`` is clear, every put blocks (a congested link)."""

    def __init__(self) -> None:
        self.stall = threading.Event()
        self.stall.set()  # not stalled
        self.blocked = threading.Event()
        self.got: dict[str, list[object]] = {}

    def _put(self, key: str, msg: object) -> None:
        if not self.stall.is_set():
            self.blocked.set()
            self.stall.wait(30)
        self.got.setdefault(key, []).append(msg)

    def publish_gaze(self, ray: GazeRay) -> None:
        self._put("gaze", ray)

    def publish_attention(self, est: AttentionEstimate) -> None:
        self._put("attention", est)

    def publish_episode(self, ep: Episode) -> None:
        self._put("episodes", ep)

    def publish_objects(self, objects: list[TableObject], *, t_ns: int) -> None:
        self._put("objects", (t_ns, objects))

    def publish_health(self, h: SensorHealth) -> None:
        self._put("health", h)

    def publish_marker(self, m: Marker) -> None:
        self._put("marker", m)

    def update_state(self, **_: object) -> None:
        pass

    def set_session(self, **_: object) -> None:
        pass


def _ctx(i: int) -> tuple[FrameSet, FrameContext]:
    t = 1_000_000_000 + i * 33_333_333
    fs = FrameSet(i, t, {"face_centre": Frame("face_centre", i, t, np.zeros((4, 4, 3), np.uint8))})
    ctx = FrameContext(fs, default_rig(), session_id=1)
    ctx.gaze = GazeRay(t, (0.0, 0.0, 300.0), (1.0, 0.0, 0.0), 0.9, "face_centre")
    ctx.attention = AttentionEstimate(t, {"cup": 1.0}, "cup", 1.0, "face_centre", 0.9)
    ctx.episodes = [Episode("fixation", "cup", t - 10**9, t, 1.0, 0.8)] if i % 10 == 0 else []
    ctx.objects = [TableObject("cup", "cup", (float(i), 0.0, 40.0), (60.0, 60.0, 80.0), (0.1, -0.2), 80.0, t)]
    ctx.health = {"face_centre": SensorHealth("face_centre", "ok" if i % 20 < 10 else "degraded", 30.0, 0, 0, 0.0)}
    return fs, ctx


def _frame_loop(stage: BusStage, frames: int) -> float:
    """Seconds the stage took for ``frames`` contexts, as the analysis thread runs it: with a gap
    after each (the analysis thread's other stages; at 30 Hz a frame has 33 ms), in which a free
    link's sender thread gets the interpreter."""
    t0 = time.perf_counter()
    for i in range(frames):
        stage.process(*_ctx(i))
        time.sleep(FRAME_GAP_S)
    return time.perf_counter() - t0


def test_a_stalled_link_does_not_hold_up_the_frame_loop_and_loses_no_lossless_message():
    runs = {}
    for stalled in (False, True):
        bus = CongestedBus()
        stage = BusStage(bus, sender=BusSender(bus, lossy_depth=4))  # type: ignore[arg-type]
        (worker,) = start_workers(stage.workers())
        if stalled:
            bus.stall.clear()
        took = _frame_loop(stage, FRAMES)
        if stalled:
            assert bus.blocked.wait(5) and not bus.stall.is_set()  # the worker is stuck in a put...
            runs["during"] = {k: len(v) for k, v in bus.got.items()}  # ...and the loop ran every frame meanwhile
            bus.stall.set()
        stage.close()
        worker.join(5)
        assert not worker.is_alive()
        runs[stalled] = (took, bus.got, stage.sender.stats())
    free, stall = runs[False], runs[True]
    # the stall (held until the frame loop finished) cost the loop nothing: within 3x of the free run
    assert stall[0] < 3 * free[0] + 0.05, (stall[0], free[0])
    assert runs["during"] == {}  # nothing got through while the link was stalled
    for took, got, stats in (free, stall):
        assert len(got["episodes"]) == FRAMES // 10 and len(got["objects"]) == FRAMES  # objects move every frame
        assert len(got["health"]) == FRAMES // 10  # on change only (every 10th frame here)
        for key in ("gaze", "attention"):
            assert len(got[key]) + stats["dropped"][key] == FRAMES
    assert free[2]["dropped"] == {"gaze": 0, "attention": 0}
    assert stall[2]["dropped"]["attention"] >= FRAMES - 4 - 1  # only the newest few (and the stuck one) went out
    assert [e.end_ns for e in stall[1]["episodes"]] == [e.end_ns for e in free[1]["episodes"]]  # in order


def test_a_backed_up_lossless_queue_warns_once_and_keeps_everything(caplog):
    bus = CongestedBus()
    sender = BusSender(bus, backlog_warn=10)  # type: ignore[arg-type]
    bus.stall.clear()
    (worker,) = start_workers([sender])
    with caplog.at_level(logging.WARNING, logger="gazetable.service.bus.sender"):
        for i in range(30):
            sender.marker(Marker(i, "prompt", "api"))
        assert bus.blocked.wait(5)
    warned = [r for r in caplog.records if "backed up" in r.getMessage()]
    assert len(warned) == 1 and "none dropped" in warned[0].getMessage()
    bus.stall.set()
    sender.close()
    worker.join(5)
    assert [m.t_ns for m in bus.got["marker"]] == list(range(30))
    assert sender.stats()["max_backlog"] >= 10 and sender.stats()["refused"] == 0
    sender.marker(Marker(99, "prompt", "api"))  # after close: refused, counted, said
    assert sender.stats()["refused"] == 1
