"""The bodies of the stage threads a pipeline spec declares (only pipeline_spec.py builds them).

``perception``: newest FrameSets from the synchronizer -> perception stages -> the handoff
(the selected face camera becomes the synchronizer's reference). ``analysis``: handoff ->
analysis stages, the newest map snapshot applied before the first one reading a mapped field
-> the host's ``finished``; offers each context to the mapping thread. ``mapping``: newest
offered context -> mapping stages on a context of its own -> a new :class:`MapSnapshot`.
"""

from __future__ import annotations

import logging
import threading
import time
from collections.abc import Callable, Sequence
from typing import Protocol

from gazetable.core.types import FrameSet
from gazetable.drivers.capture import lower_thread_priority
from gazetable.service.handoff import LatestSlot
from gazetable.service.mapping import MapSnapshot, apply_snapshot, freeze_heap
from gazetable.service.pipeline import Pipeline
from gazetable.service.stage import FrameContext, Stage
from gazetable.service.store import SessionEnd
from gazetable.service.synchronizer import Synchronizer

logger = logging.getLogger(__name__)

FREEZE_AFTER_FRAMESETS = 90  # the heap is frozen again once the lazily built per-camera landmarkers exist
_COPIED = ("frameset", "rig", "session_id", "child_code", "health")  # what every mapping context starts with


class LoopHost(Protocol):
    """What the loops need from the daemon that runs them."""

    def begin(self, frameset: FrameSet) -> FrameContext: ...

    def session(self) -> tuple[int | None, str | None]: ...

    def beat(self, thread: str) -> None: ...

    def sources_ended(self) -> bool: ...

    def request_stop(self, reason: str, *, state: SessionEnd = "finished") -> None: ...

    def finished(self, ctx: FrameContext) -> None: ...


class FrameLoops:
    """The three loops over one pipeline's stage slices, and the hand-offs between them."""

    def __init__(self, *, pipeline: Pipeline, synchronizer: Synchronizer, host: LoopHost,
                 perception: Sequence[Stage], analysis: Sequence[Stage], snapshot_at: int,
                 mapping: Sequence[Stage], mapping_inputs: Sequence[str], map_after_analysis: bool,
                 sync_backlog: int, handoff_depth: int, gc_freeze: bool, mapping_nice: int,
                 table_depth_ids: Sequence[str], idle_wait_s: float = 0.1) -> None:
        self.pipeline, self.synchronizer, self.host = pipeline, synchronizer, host
        self.perception_stages = list(perception)
        self.analysis_pre, self.analysis_post = list(analysis[:snapshot_at]), list(analysis[snapshot_at:])
        self.mapping_stages = list(mapping)
        self.mapping_inputs = tuple(dict.fromkeys((*_COPIED, *mapping_inputs)))
        self.map_after_analysis = map_after_analysis
        self.sync_backlog, self.gc_freeze, self.mapping_nice = sync_backlog, gc_freeze, mapping_nice
        self.idle_wait_s = idle_wait_s
        self.table_depth_ids = list(table_depth_ids)
        self.handoff: LatestSlot[FrameContext] = LatestSlot(depth=handoff_depth)
        self.map_slot: LatestSlot[FrameContext] = LatestSlot(depth=1)  # the mapping thread wants the newest only
        self.snapshot: MapSnapshot | None = None  # replaced whole by the mapping thread (atomic under the GIL)
        self.perceived = 0  # through the perception stages (some then replaced in the handoff)
        self.framesets = 0  # through every analysis stage
        self.complete_framesets = 0
        self._stop = threading.Event()

    def stop(self) -> None:
        self._stop.set()

    def guarded(self, body: Callable[[], None]) -> None:
        """Run a loop; the loop itself failing (not a stage: those are isolated) stops the daemon."""
        try:
            body()
        except Exception as exc:  # noqa: BLE001
            logger.exception("frame loop failed")
            self.host.request_stop(f"frame loop failed: {type(exc).__name__}: {exc}", state="interrupted")

    def perception(self) -> None:
        try:
            while not self._stop.is_set():
                fs = self.synchronizer.next_latest(timeout_s=self.idle_wait_s, backlog=self.sync_backlog)
                self.host.beat("perception")
                if fs is None or not fs.frames:
                    # Ticks keep coming at the nominal rate with every sensor missing once the
                    # sources are done; a finished replay ends the session rather than idling.
                    if self.host.sources_ended():
                        self.host.request_stop("every device reached its end")
                        break
                    if fs is None:
                        continue
                ctx = self.host.begin(fs)
                ctx.stamps_ns.update(self.synchronizer.last_stamps_ns)
                self.pipeline.run_stages(ctx, self.perception_stages)
                sel = ctx.selected_sensor
                if sel is not None and sel != self.synchronizer.reference_sensor and sel in fs.frames:
                    self.synchronizer.set_reference(sel)  # the next FrameSets wait for this camera only
                self.perceived += 1
                if self.gc_freeze and self.perceived == FREEZE_AFTER_FRAMESETS:
                    freeze_heap(f"{FREEZE_AFTER_FRAMESETS} FrameSets", generation=1)  # not a full pass mid-run
                ctx.stamps_ns["perceived"] = time.monotonic_ns()
                self.handoff.put(ctx)
        finally:
            self.handoff.close()

    def analysis(self) -> None:
        try:
            while True:
                ctx = self.handoff.take(self.idle_wait_s)
                self.host.beat("analysis")
                if ctx is None:
                    if self.handoff.closed or self._stop.is_set():
                        break
                    continue
                ctx.stamps_ns["analysis"] = time.monotonic_ns()
                ctx.session_id, ctx.child_code = self.host.session()  # a session may have switched
                self.pipeline.run_stages(ctx, self.analysis_pre)
                if self.mapping_stages:
                    if not self.map_after_analysis:
                        self.map_slot.put(ctx)  # read-only there: the mapping thread fills a context of its own
                    apply_snapshot(ctx, self.snapshot, table_depth_ids=self.table_depth_ids)
                self.pipeline.run_stages(ctx, self.analysis_post)
                if self.mapping_stages and self.map_after_analysis:
                    self.map_slot.put(ctx)
                self.framesets += 1
                self.complete_framesets += not ctx.frameset.missing
                try:
                    self.host.finished(ctx)
                except Exception:  # noqa: BLE001 - an observer must not stop the loop
                    logger.exception("on_frameset callback failed")
        finally:
            self.map_slot.close()

    def mapping(self) -> None:
        lower_thread_priority(self.mapping_nice, what="stage-mapping")
        while True:
            src = self.map_slot.take(self.idle_wait_s)
            self.host.beat("mapping")
            if src is None:
                if self.map_slot.closed or self._stop.is_set():
                    break
                continue
            own = FrameContext(**{f: getattr(src, f) for f in self.mapping_inputs})
            self.pipeline.run_stages(own, self.mapping_stages)
            self.snapshot = MapSnapshot.of(own)

    def stats(self) -> dict[str, object]:
        return {"framesets": self.framesets, "complete_framesets": self.complete_framesets,
                "perceived": self.perceived, "handoff": self.handoff.stats(), "mapping_slot": self.map_slot.stats()}
