"""The daemon: capture threads -> synchronizer -> ordered stages -> store, started and stopped in order.

The composition root (``gazetable.cli``) builds the devices, the stages and the store and hands
them over; the daemon owns their life. Start order: session in the store, the two stage threads,
capture threads (producers last so nothing piles up before the consumer runs). Stop order is
the reverse: capture threads, stage threads, stages, session end, store; every thread is joined
within ``stop_timeout_s`` (2 s). SIGTERM/SIGINT request that stop; so do a full or read-only
disk (the session is then marked ``interrupted`` with the store's message) and the end of every
device (a replay without looping).

The frame loop is two threads so two cores overlap its halves: ``stage-perception`` takes the
newest FrameSets from the synchronizer (older ones counted as superseded) and runs the stages up
to ``split_after`` (face -> selector); ``stage-analysis`` runs the rest (gaze, objects ... bus)
on the newest contexts handed over in a :class:`~gazetable.service.handoff.LatestSlot` (replaced
ones counted). Both keep order. The 5 Hz objects and map stages (``mapping_stages``) run in a
third thread, ``stage-mapping``, on the newest context the analysis thread offers it (after gaze,
whose head position the map keeps out); it publishes an immutable :class:`MapSnapshot` that the
analysis thread hands to attention (its age in ``ctx.map_age_ms``), so their ~30-40 ms
bursts no longer hold up the 30 Hz gaze path. WATCHDOG is sent only while every thread comes
round its loop.

Latency: the synchronizer decides a FrameSet when the tracked face camera's frame is in (the
selector's choice is its reference; the other sensors give their newest frames), the
selector's periodic checks of the other cameras run in the face stage's worker thread, MJPG
frames are decoded only when a stage looks at them, the 5 Hz mapping thread runs at a lower
priority, and the start-up heap is frozen out of the cyclic GC (docs/BENCHMARKS.md "Performance").
"""

from __future__ import annotations

import logging
import signal
import threading
import time
from collections.abc import Callable, Mapping, Sequence
from types import FrameType
from typing import Any, Literal

from gazetable.core.rig import Rig, rig_to_dict
from gazetable.core.types import SensorHealth
from gazetable.drivers.base import Device
from gazetable.drivers.capture import CaptureThread, lower_thread_priority
from gazetable.service.config import Config
from gazetable.service.handoff import Heartbeats, LatestSlot
from gazetable.service.mapping import MapSnapshot, apply_snapshot, freeze_heap
from gazetable.service.pipeline import Pipeline
from gazetable.service.sdnotify import Notifier
from gazetable.service.stage import FrameContext, Stage
from gazetable.service.store import Store
from gazetable.service.synchronizer import Synchronizer

logger = logging.getLogger(__name__)

_HEALTH_PERIOD_S = 0.5
SIGNAL_POLL_S = 0.1  # the main thread's longest wait, so a signal taken by another thread acts within it
# The perception thread runs the stages up to and including this one. Measured offline
# (bench/e2e_demand.py) face + MediaPipe ~27 ms, gaze ~2.4, the analysis stages ~11-21 ms per
# FrameSet: the gaze stage goes with the analysis half, which has the time.
PERCEPTION_LAST_STAGE = "selector"
_THREADS = ("perception", "analysis")
# Stages of the third thread (when present): slow-moving table state, updated at their own period.
MAPPING_STAGES = ("objects", "map", "saliency", "map_labels")
# Slack on each side of the perception thread: strictly-newest would drop a FrameSet at every
# jitter past the period (a slow face frame, a slow analysis one). Two FrameSets behind the
# newest before older ones are superseded: in 600 s at 30 fps one place more superseded 36, two
# superseded 2, with p95 latency within 1.11x (bench/end_to_end.py --backlog1-baseline); a
# FrameSet waits at most two periods more, and only in those bursts.
SYNC_BACKLOG = 2
HANDOFF_DEPTH = 2
# FrameSets are decided when the tracked face camera's frame arrives (the selector's choice is
# the synchronizer's reference), not when all five free-running sensors are in: that wait was
# 22 ms at the median before the face was looked at (docs/BENCHMARKS.md "Performance").
SYNC_WAIT_FOR: Literal["all", "reference"] = "reference"
# Nice increments by thread kind, none by default: capture threads niced delayed the tracked
# camera's own frame (end-to-end p95 1.34x). The mapping thread at +10 was dropped for robot-trial
# latencies two frames late under load, later traced to a scripted blink in that test, not to
# the nice; it has not been re-measured since (bench/end_to_end.py --nice-mapping). The
# mechanism stays for rigs where it pays.
THREAD_NICE = {"capture": 0, "mapping": 0}
# The heap after start-up (imported libraries, models, stages: millions of objects) is frozen out
# of the cyclic GC: a full collection scanning it held the GIL for 60-200 ms, stopping every
# stage at once (bench/end_to_end.py's GC line). Again after this many FrameSets, once the
# lazily built per-camera landmarkers exist.
FREEZE_AFTER_FRAMESETS = 90
# The mapping thread gets each FrameSet once its attention is done, not before: handed over
# before, its 5 Hz updates (~25 ms of numpy and Python) started exactly when attention did and
# the two shared the GIL (attention p95 11 ms against 3 ms with no map updates).
MAP_AFTER_ANALYSIS = True


class Daemon:
    """Runs one table's frame loop.

    Args:
        config: the validated service config (table id, session options).
        devices: opened by their capture threads; stopped and closed on stop.
        stages: in pipeline order (a :class:`~gazetable.service.pipeline.StoreStage` among them
            to persist results).
        store: the store (a session is started in it), or ``None`` to store nothing.
        rig: the rig (default: the one the config names).
        sensor_ids: the sensors each FrameSet covers (default: the config's streams, else the rig's).
        period_ns: FrameSet period (default: from the fastest configured stream, else 30 Hz).
        notifier: systemd notify (READY once running, WATCHDOG from the frame loop).
        on_frameset: called after the stages with each context (benchmarks, tests, dashboard).
        close_store: close the store on stop (False when the web layer keeps reading it).
        split_after: the last stage of the perception thread; the analysis thread runs the rest
            (every stage, when no stage has that name).
        sync_backlog: FrameSets the perception thread may lag behind the newest before older
            ones are superseded (0: always the newest).
        handoff_depth: contexts kept between the threads (1: only the newest).
        mapping_stages: names of the stages run in the ``stage-mapping`` thread (those present;
            none: no third thread, they run in order in the analysis thread).
        sync_wait_for: the synchronizer's policy (``"reference"``: decide on the selected face
            camera's frame; ``"all"``: wait for every sensor).
        thread_nice: nice increments by thread kind (``"capture"``, ``"mapping"``); {} keeps all at
            the process's priority.
        gc_freeze: freeze the start-up heap out of the cyclic GC (see :func:`freeze_heap`).
        map_after_analysis: hand each FrameSet to the mapping thread after its attention (True)
            or before it (False; the benchmarks' baseline).
    """

    def __init__(self, config: Config, *, devices: Sequence[Device], stages: Sequence[Stage], store: Store | None,
                 rig: Rig | None = None, sensor_ids: Sequence[str] | None = None, period_ns: int | None = None,
                 stall_s: float = 1.0, stop_timeout_s: float = 2.0, notifier: Notifier | None = None,
                 on_frameset: Callable[[FrameContext], None] | None = None, close_store: bool = True,
                 split_after: str | None = PERCEPTION_LAST_STAGE, sync_backlog: int = SYNC_BACKLOG,
                 handoff_depth: int = HANDOFF_DEPTH, mapping_stages: Sequence[str] = MAPPING_STAGES,
                 sync_wait_for: Literal["all", "reference"] = SYNC_WAIT_FOR,
                 thread_nice: Mapping[str, int] | None = None, gc_freeze: bool = True,
                 map_after_analysis: bool = MAP_AFTER_ANALYSIS) -> None:
        if not devices:
            raise ValueError("the daemon needs at least one device")
        self.config = config
        self.devices = list(devices)
        self.store = store
        self.rig = rig if rig is not None else config.load_rig()
        ids = list(sensor_ids or config.sensor_ids() or self.rig.sensors)
        self.rig.require(ids)
        fps = max((s.fps for d in config.devices for s in d.streams), default=30.0)
        # until the selector has chosen, the first face camera sets the pace
        faces = [sp.sensor_id for sp in self.rig.by_role("face_cam") if sp.sensor_id in ids]
        self.synchronizer = Synchronizer(ids, period_ns=int(period_ns or 1e9 / fps), wait_for=sync_wait_for,
                                         reference_sensor=faces[0] if faces else None)
        self.pipeline = Pipeline(stages, rig=self.rig)
        names = [st.name for st in self.pipeline.stages]
        cut = names.index(split_after) + 1 if split_after in names else 0
        self._perception_stages, rest = self.pipeline.stages[:cut], self.pipeline.stages[cut:]
        mapping = set(mapping_stages)
        self._mapping_stages = [st for st in rest if st.name in mapping]
        # analysis: the stages before the first mapping stage, then (snapshot applied) the others
        first = next((i for i, st in enumerate(rest) if st.name in mapping), len(rest))
        self._analysis_pre = [st for st in rest[:first] if st.name not in mapping]
        self._analysis_post = [st for st in rest[first:] if st.name not in mapping]
        self._threads = _THREADS + (("mapping",) if self._mapping_stages else ())
        self._handoff: LatestSlot[FrameContext] = LatestSlot(depth=handoff_depth)
        self._map_slot: LatestSlot[FrameContext] = LatestSlot(depth=1)  # the mapping thread wants the newest only
        self._table_depth_ids = [sp.sensor_id for sp in self.rig.by_role("table_depth") if sp.sensor_id in ids]
        self.snapshot: MapSnapshot | None = None  # replaced whole by the mapping thread (atomic under the GIL)
        self.sync_backlog = int(sync_backlog)
        self.map_after_analysis = bool(map_after_analysis)
        self.thread_nice = dict(THREAD_NICE if thread_nice is None else thread_nice)
        self.gc_freeze = bool(gc_freeze)
        self._beats = Heartbeats(self._threads, stale_s=1.0)
        self._idle_wait_s = 0.1
        self.stall_s = stall_s
        self.stop_timeout_s = stop_timeout_s
        self.notifier = notifier or Notifier()
        self.on_frameset = on_frameset
        self.close_store = close_store
        self.session_id: int | None = None
        self.child_code: str | None = config.session.child_code
        self.framesets = 0  # through every stage
        self.complete_framesets = 0
        self.perceived = 0  # through the perception stages (some then replaced in the handoff)
        self.stop_reason = ""
        self._stop_state: Literal["finished", "interrupted"] = "finished"
        self._stop_requested = threading.Event()
        self._loop_stop = threading.Event()
        self._captures: list[CaptureThread] = []
        self._loops: list[threading.Thread] = []
        self._health: dict[str, SensorHealth] = {}
        self._health_at = 0.0
        self._started = False
        self._stopped = False
        self._stop_lock = threading.Lock()
        if store is not None:
            store.add_fatal_callback(self._store_failed)

    # -- start / stop --------------------------------------------------------------------------
    def start(self) -> None:
        """Start the session, the stage loop and the capture threads (in that order)."""
        if self._started:
            raise RuntimeError("daemon already started")
        self._started = True
        if self.gc_freeze:
            freeze_heap("daemon start")
        if self.store is not None:
            self.session_id = self.store.start_session(
                table_id=self.config.table_id, child_code=self.config.session.child_code,
                config=self.config.model_dump(mode="json"), rig=rig_to_dict(self.rig))
        # A thread is hung once it misses its loop for half the watchdog period (systemd's limit
        # is the whole period); idle waits are a third of that so an idle thread never looks hung.
        stale_s = self.notifier.watchdog_interval_s or 1.0
        self._beats = Heartbeats(self._threads, stale_s=stale_s)
        self._idle_wait_s = min(0.1, stale_s / 3.0)
        bodies = (self._perception_body, self._analysis_body, self._mapping_body)
        self._loops = [threading.Thread(target=self._run_loop, args=(body,), name=f"stage-{name}", daemon=True)
                       for name, body in zip(self._threads, bodies)]
        for t in self._loops:
            t.start()
        for dev in self.devices:
            self._captures.append(CaptureThread(dev, self.synchronizer.push, stall_s=self.stall_s,
                                                nice=self.thread_nice.get("capture", 0)))
        logger.info("daemon running: table %s, %d device(s), sensors %s, stages %s, session %s",
                    self.config.table_id, len(self.devices), self.synchronizer.sensor_ids,
                    [s.name for s in self.pipeline.stages], self.session_id)
        self.notifier.ready(f"table {self.config.table_id}: running")

    def request_stop(self, reason: str, *, state: Literal["finished", "interrupted"] = "finished") -> None:
        """Ask for a stop (from any thread or a signal handler); :meth:`wait` then returns."""
        if not self._stop_requested.is_set():
            self.stop_reason, self._stop_state = reason, state
            logger.info("stop requested: %s", reason)
        self._stop_requested.set()

    def wait(self, timeout_s: float | None = None) -> bool:
        """Block until a stop is requested; True if it was.

        In slices of :data:`SIGNAL_POLL_S`: the kernel may hand a process-directed SIGTERM to any
        thread (zenoh's, MediaPipe's, a capture thread), and Python runs its handler only when
        the main thread next runs bytecode, which one long lock wait would put off until it ends
        (for ``timeout_s=None``, never; then systemd SIGKILLs the service).
        """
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
        for cap in reversed(self._captures):
            cap.stop(timeout_s=max(0.05, deadline - time.monotonic()))
        self._loop_stop.set()
        for t in self._loops:
            t.join(max(0.05, deadline - time.monotonic()))
        # A stage still inside a call is not closed under its thread (closing a MediaPipe graph
        # mid-call can crash or hang); the process exit releases it.
        slices = dict(zip(self._threads, (self._perception_stages, self._analysis_pre + self._analysis_post,
                                          self._mapping_stages)))
        stuck = [name for name, t in zip(self._threads, self._loops) if t.is_alive()]
        left = [st for name in stuck for st in slices[name]]
        if stuck:
            logger.error("stage thread(s) %s still running after %.1f s: stages %s left open", stuck,
                         self.stop_timeout_s, [st.name for st in left])
        self.pipeline.close(skip=left)
        alive = [t.name for t in self.threads() if t.is_alive()]
        if alive:
            logger.error("threads still running after %.1f s: %s", self.stop_timeout_s, alive)
        if self.store is not None:
            if self.session_id is not None:
                try:
                    self.store.end_session(self.session_id, state=self._stop_state, reason=self.stop_reason)
                except Exception:  # noqa: BLE001 - the disk may be gone; the next start marks it
                    logger.exception("could not mark session %s ended", self.session_id)
            if self.close_store:
                self.store.close()
        self.notifier.close()
        logger.info("daemon stopped (%s): %d framesets, %d complete", self.stop_reason or "stop",
                    self.framesets, self.complete_framesets)

    def run(self, *, duration_s: float | None = None) -> int:
        """Start, serve until SIGTERM/SIGINT (or ``duration_s``), stop. Returns an exit code."""
        old: dict[int, Any] = {}
        main = threading.current_thread() is threading.main_thread()
        if main:
            for sig in (signal.SIGTERM, signal.SIGINT):
                old[sig] = signal.signal(sig, self._on_signal)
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

    # -- frame loop ----------------------------------------------------------------------------
    def _run_loop(self, body: Callable[[], None]) -> None:
        try:
            body()
        except Exception as exc:  # noqa: BLE001 - stages are isolated; this is the loop itself failing
            logger.exception("frame loop failed")
            self.request_stop(f"frame loop failed: {type(exc).__name__}: {exc}", state="interrupted")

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

    def _beat(self, name: str) -> None:
        self._beats.beat(name)
        if self._beats.fresh():  # a stage hung in the other thread silences systemd's watchdog
            self.notifier.watchdog()

    def _perception_body(self) -> None:
        try:
            while not self._loop_stop.is_set():
                fs = self.synchronizer.next_latest(timeout_s=self._idle_wait_s, backlog=self.sync_backlog)
                self._beat("perception")
                if fs is None or not fs.frames:
                    # Ticks keep coming at the nominal rate with every sensor missing once the
                    # sources are done; a finished replay ends the session rather than idling.
                    if self._captures and all(c.ended for c in self._captures):
                        self.request_stop("every device reached its end")
                        break
                    if fs is None:
                        continue
                ctx = self.pipeline.begin(fs, session_id=self.session_id, child_code=self.child_code,
                                          health=self.health())
                ctx.stamps_ns.update(self.synchronizer.last_stamps_ns)
                self.pipeline.run_stages(ctx, self._perception_stages)
                sel = ctx.selected_sensor
                if sel is not None and sel != self.synchronizer.reference_sensor and sel in fs.frames:
                    self.synchronizer.set_reference(sel)  # the next FrameSets wait for this camera only
                self.perceived += 1
                if self.gc_freeze and self.perceived == FREEZE_AFTER_FRAMESETS:
                    freeze_heap(f"{FREEZE_AFTER_FRAMESETS} FrameSets", generation=1)  # not a 0.65 s full pass mid-run
                ctx.stamps_ns["perceived"] = time.monotonic_ns()
                self._handoff.put(ctx)
        finally:
            self._handoff.close()

    def _analysis_body(self) -> None:
        try:
            self._analysis_loop()
        finally:
            self._map_slot.close()

    def _analysis_loop(self) -> None:
        while True:
            ctx = self._handoff.take(self._idle_wait_s)
            self._beat("analysis")
            if ctx is None:
                if self._handoff.closed or self._loop_stop.is_set():
                    break
                continue
            ctx.stamps_ns["analysis"] = time.monotonic_ns()
            ctx.session_id, ctx.child_code = self.session_id, self.child_code  # a session may have switched
            self.pipeline.run_stages(ctx, self._analysis_pre)
            if self._mapping_stages:
                if not self.map_after_analysis:
                    self._map_slot.put(ctx)  # read-only there: the mapping thread fills a context of its own
                self._apply_snapshot(ctx)
            self.pipeline.run_stages(ctx, self._analysis_post)
            if self._mapping_stages and self.map_after_analysis:
                self._map_slot.put(ctx)
            self.framesets += 1
            self.complete_framesets += not ctx.frameset.missing
            if self.on_frameset is not None:
                try:
                    self.on_frameset(ctx)
                except Exception:  # noqa: BLE001 - an observer must not stop the loop
                    logger.exception("on_frameset callback failed")

    def _apply_snapshot(self, ctx: FrameContext) -> None:
        apply_snapshot(ctx, self.snapshot, table_depth_ids=self._table_depth_ids)

    def _mapping_body(self) -> None:
        lower_thread_priority(self.thread_nice.get("mapping", 0), what="stage-mapping")
        while True:
            src = self._map_slot.take(self._idle_wait_s)
            self._beat("mapping")
            if src is None:
                if self._map_slot.closed or self._loop_stop.is_set():
                    break
                continue
            own = FrameContext(frameset=src.frameset, rig=src.rig, session_id=src.session_id,
                               child_code=src.child_code, gaze=src.gaze, health=src.health)
            self.pipeline.run_stages(own, self._mapping_stages)
            self.snapshot = MapSnapshot.of(own)

    # -- state ---------------------------------------------------------------------------------
    def health(self) -> dict[str, SensorHealth]:
        """Every sensor's health, refreshed at most every 0.5 s (capture threads compute it)."""
        now = time.monotonic()
        if now - self._health_at >= _HEALTH_PERIOD_S:
            merged: dict[str, SensorHealth] = {}
            for cap in self._captures:
                merged.update(cap.health())
            self._health, self._health_at = merged, now
        return dict(self._health)

    def threads(self) -> list[Any]:
        """The daemon's threads (capture threads and the stage threads), for join checks."""
        return [*self._captures, *self._loops]

    def status(self) -> dict[str, Any]:
        """A snapshot for the state queryable, the dashboard and benchmarks."""
        return {"table_id": self.config.table_id, "session_id": self.session_id, "framesets": self.framesets,
                "complete_framesets": self.complete_framesets, "perceived": self.perceived,
                "handoff": self._handoff.stats(), "mapping_slot": self._map_slot.stats(), "loop_age_s": self._beats.ages_s(), "sync": self.synchronizer.stats(),
                "stages": self.pipeline.stage_stats(), "health": {k: v.to_dict() for k, v in self.health().items()},
                "store": None if self.store is None else self.store.writer_stats(),
                "stopping": self._stop_requested.is_set(), "stop_reason": self.stop_reason}
