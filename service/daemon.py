"""The daemon's lifecycle: start, stop, health, watchdog and sessions of one table's frame loop.

The composition root (``gazetable.cli``) builds the devices, the pipeline spec (which stage runs
in which thread: service/pipeline_spec.py) and the store; the daemon owns their life. Start:
session, stage threads, capture threads (producers last). Stop, the reverse: capture threads,
stage threads, stages (which end their workers), session end, store, every thread joined within
``stop_timeout_s``. SIGTERM/SIGINT, a full or read-only disk (session ``interrupted``) and the
end of every device request the stop. WATCHDOG goes out only while every stage thread loops.
"""

from __future__ import annotations

import logging
import signal
import threading
import time
from collections.abc import Callable, Sequence
from types import FrameType
from typing import Any

from gazetable.core.rig import Rig, rig_to_dict
from gazetable.core.types import FrameSet, SensorHealth
from gazetable.drivers.base import Device
from gazetable.drivers.capture import CaptureThread
from gazetable.service import pipeline_spec
from gazetable.service.config import Config
from gazetable.service.handoff import Heartbeats
from gazetable.service.mapping import freeze_heap
from gazetable.service.pipeline import Pipeline
from gazetable.service.pipeline_spec import PipelineSpec
from gazetable.service.sdnotify import Notifier
from gazetable.service.stage import FrameContext
from gazetable.service.store import SessionEnd, Store
from gazetable.service.synchronizer import Synchronizer

logger = logging.getLogger(__name__)

SIGNAL_POLL_S = 0.1  # the main thread's longest wait, so a signal taken by another thread acts within it


class Daemon:
    """Runs one table's frame loop.

    Args:
        config: the validated service config (table id, session options).
        devices: opened by their capture threads; stopped and closed on stop.
        spec: the stages, where each runs and what it reads and writes (a
            :class:`~gazetable.service.pipeline.StoreStage` among them to persist results).
        store: the store (a session is started in it), or ``None`` to store nothing.
        rig: the rig (default: the one the config names).
        sensor_ids: the sensors each FrameSet covers (default: the config's streams, else the rig's).
        period_ns: FrameSet period (default: from the fastest configured stream, else 30 Hz).
        notifier: systemd notify (READY once running, WATCHDOG from the frame loop).
        on_frameset: called after the stages with each context (benchmarks, tests).
        close_store: close the store on stop (False when the web layer keeps reading it).
    """

    def __init__(self, config: Config, *, devices: Sequence[Device], spec: PipelineSpec, store: Store | None,
                 rig: Rig | None = None, sensor_ids: Sequence[str] | None = None, period_ns: int | None = None,
                 stall_s: float = 1.0, stop_timeout_s: float = 2.0, notifier: Notifier | None = None,
                 on_frameset: Callable[[FrameContext], None] | None = None, close_store: bool = True) -> None:
        if not devices:
            raise ValueError("the daemon needs at least one device")
        self.config, self.devices, self.spec, self.store = config, list(devices), spec, store
        self.rig = rig if rig is not None else config.load_rig()
        ids = list(sensor_ids or config.sensor_ids() or self.rig.sensors)
        self.rig.require(ids)
        fps = max((s.fps for d in config.devices for s in d.streams), default=30.0)
        # until the selector has chosen, the first face camera sets the pace
        faces = [sp.sensor_id for sp in self.rig.by_role("face_cam") if sp.sensor_id in ids]
        self.synchronizer = Synchronizer(ids, period_ns=int(period_ns or 1e9 / fps), wait_for=spec.sync_wait_for,
                                         reference_sensor=faces[0] if faces else None)
        self.pipeline = Pipeline([s.stage for s in spec.stages], rig=self.rig)
        self.stall_s, self.stop_timeout_s = stall_s, stop_timeout_s
        self.notifier = notifier or Notifier()
        self._beats = Heartbeats(spec.threads, stale_s=1.0)
        self.stage_threads = pipeline_spec.build(spec, pipeline=self.pipeline, synchronizer=self.synchronizer, host=self)
        self.on_frameset, self.close_store = on_frameset, close_store
        self.session_id: int | None = None
        self.child_code: str | None = config.session.child_code
        self.stop_reason = ""
        self._stop_state: SessionEnd = "finished"
        self._stop_requested = threading.Event()
        self._captures: list[CaptureThread] = []
        self._health: dict[str, SensorHealth] = {}
        self._health_at = 0.0  # time.monotonic() of the last refresh
        self._started = self._stopped = False
        self._stop_lock = threading.Lock()
        if store is not None:
            store.add_fatal_callback(self._store_failed)

    # -- start / stop --------------------------------------------------------------------------
    def start(self) -> None:
        """Start the session, the stage threads and the capture threads (in that order)."""
        if self._started:
            raise RuntimeError("daemon already started")
        self._started = True
        if self.spec.gc_freeze:
            freeze_heap("daemon start")
        if self.store is not None:
            self.session_id = self.store.start_session(
                table_id=self.config.table_id, child_code=self.config.session.child_code,
                config=self.config.model_dump(mode="json"), rig=rig_to_dict(self.rig))
        # A thread is hung once it misses its loop for half the watchdog period (systemd's limit
        # is the whole period); idle waits are a third of that so an idle thread never looks hung.
        stale_s = self.notifier.watchdog_interval_s or 1.0
        self._beats = Heartbeats(self.spec.threads, stale_s=stale_s)
        self.stage_threads.start(idle_wait_s=min(0.1, stale_s / 3.0))
        for dev in self.devices:
            self._captures.append(CaptureThread(dev, self.synchronizer.push, stall_s=self.stall_s,
                                                nice=int(self.spec.nice.get("capture", 0))))
        logger.info("daemon running: table %s, %d device(s), sensors %s, session %s; stages:\n  %s",
                    self.config.table_id, len(self.devices), self.synchronizer.sensor_ids, self.session_id,
                    "\n  ".join(self.spec.describe()))
        self.notifier.ready(f"table {self.config.table_id}: running")

    def request_stop(self, reason: str, *, state: SessionEnd = "finished") -> None:
        """Ask for a stop (from any thread or a signal handler); :meth:`wait` then returns."""
        if not self._stop_requested.is_set():
            self.stop_reason, self._stop_state = reason, state
            logger.info("stop requested: %s", reason)
        self._stop_requested.set()

    def wait(self, timeout_s: float | None = None) -> bool:
        """Block until a stop is requested; True if it was. In slices of :data:`SIGNAL_POLL_S`: a
        SIGTERM the kernel hands to another thread runs its Python handler only when the main
        thread next runs bytecode, which one long lock wait would put off until it ends."""
        deadline = None if timeout_s is None else time.monotonic() + timeout_s
        while True:
            left = SIGNAL_POLL_S if deadline is None else min(SIGNAL_POLL_S, deadline - time.monotonic())
            if left <= 0:
                return self._stop_requested.is_set()
            if self._stop_requested.wait(left):
                return True

    def stop(self) -> None:
        """Stop everything in reverse start order; every thread joined within ``stop_timeout_s``."""
        with self._stop_lock:
            if self._stopped:
                return
            self._stopped = True
        self._stop_requested.set()
        self.notifier.stopping()
        deadline = time.monotonic() + self.stop_timeout_s
        left = lambda: max(0.05, deadline - time.monotonic())  # noqa: E731
        for cap in reversed(self._captures):
            cap.stop(timeout_s=left())
        # A stage still inside a call is not closed under its thread (closing a MediaPipe graph
        # mid-call can crash or hang); the process exit releases it.
        stuck = self.stage_threads.join(left)
        if stuck:
            logger.error("stage thread(s) still running after %.1f s: stages %s left open", self.stop_timeout_s,
                         [st.name for st in stuck])
        self.pipeline.close(skip=stuck)
        self.stage_threads.join_workers(left)
        alive = [t.name for t in self.threads() if t.is_alive()]
        if alive:
            logger.error("threads still running after %.1f s: %s", self.stop_timeout_s, alive)
        if self.store is not None:
            if self.session_id is not None:
                try:
                    self.store.end_session(self.session_id, state=self._stop_state, reason=self.stop_reason)
                except Exception as exc:  # noqa: BLE001 - the disk may be gone; the next start marks it
                    logger.error("could not mark session %s ended (%s); the next start marks it", self.session_id, exc)
            if self.close_store:
                self.store.close()
        self.notifier.close()
        logger.info("daemon stopped (%s): %d framesets, %d complete", self.stop_reason or "stop",
                    self.framesets, self.complete_framesets)

    def run(self, *, duration_s: float | None = None) -> int:
        """Start, serve until SIGTERM/SIGINT (or ``duration_s``), stop. Returns an exit code."""
        main = threading.current_thread() is threading.main_thread()
        old = {sig: signal.signal(sig, self._on_signal) for sig in (signal.SIGTERM, signal.SIGINT)} if main else {}
        try:
            self.start()
            if not self.wait(duration_s):
                self.request_stop(f"ran for {duration_s} s")
        finally:
            self.stop()
            for sig, handler in old.items():
                signal.signal(sig, handler)
        return 1 if self._stop_state == "interrupted" else 0

    def _on_signal(self, signum: int, frame: FrameType | None) -> None:
        self.request_stop(f"signal {signal.Signals(signum).name}")

    def _store_failed(self, message: str) -> None:
        self.request_stop(message, state="interrupted")

    def attach_session(self, session_id: int, child_code: str | None) -> None:
        """Store from now on into ``session_id`` (started elsewhere, e.g. by the therapist's API).

        The session the daemon was storing into is finished first, so rows never go to two.
        """
        old = self.session_id
        if old is not None and old != session_id and self.store is not None:
            self.store.end_session(old, state="finished", reason=f"replaced by session {session_id}")
        self.session_id, self.child_code = session_id, child_code
        logger.info("storing into session %s (child %s)", session_id, child_code or "-")

    def detach_session(self, session_id: int) -> None:
        """Stop storing into ``session_id`` (it was ended elsewhere); the pipeline keeps running."""
        if self.session_id == session_id:
            self.session_id = None
            logger.info("session %s stopped; measuring without storing until a new session starts", session_id)

    # -- what the stage threads call (frame_loops.LoopHost) ------------------------------------
    def begin(self, frameset: FrameSet) -> FrameContext:
        return self.pipeline.begin(frameset, session_id=self.session_id, child_code=self.child_code,
                                   health=self.health())

    def session(self) -> tuple[int | None, str | None]:
        return self.session_id, self.child_code

    def beat(self, thread: str) -> None:
        self._beats.beat(thread)
        if self._beats.fresh():  # a stage hung in another thread silences systemd's watchdog
            self.notifier.watchdog()

    def sources_ended(self) -> bool:
        return bool(self._captures) and all(c.ended for c in self._captures)

    def finished(self, ctx: FrameContext) -> None:
        if self.on_frameset is not None:
            self.on_frameset(ctx)

    def health(self) -> dict[str, SensorHealth]:
        """Every sensor's health, refreshed at most every 0.5 s (capture threads compute it)."""
        if time.monotonic() - self._health_at >= 0.5:
            self._health = {k: h for cap in self._captures for k, h in cap.health().items()}
            self._health_at = time.monotonic()
        return dict(self._health)

    def threads(self) -> list[Any]:
        """The daemon's threads (capture threads, stage threads, workers), for join checks."""
        return [*self._captures, *self.stage_threads.threads]

    framesets = property(lambda self: self.stage_threads.loops.framesets, doc="FrameSets through every stage")
    complete_framesets = property(lambda self: self.stage_threads.loops.complete_framesets)
    perceived = property(lambda self: self.stage_threads.loops.perceived, doc="FrameSets through perception")

    def status(self) -> dict[str, Any]:
        """A snapshot for the state queryable, the dashboard and benchmarks."""
        return {"table_id": self.config.table_id, "session_id": self.session_id, **self.stage_threads.loops.stats(),
                "loop_age_s": self._beats.ages_s(), "sync": self.synchronizer.stats(),
                "stages": self.pipeline.stage_stats(), "health": {k: v.to_dict() for k, v in self.health().items()},
                "stage_faults": {k: f.as_dict() for k, f in self.pipeline.faults().items()},
                "store": None if self.store is None else self.store.writer_stats(),
                "stopping": self._stop_requested.is_set(), "stop_reason": self.stop_reason}
