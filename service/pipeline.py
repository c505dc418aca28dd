"""The ordered stage runner, and the stage that writes each frame's results to the store.

The runner strips ``Frame.truth`` from every FrameSet before the first stage (ground truth is
for benchmarks only), runs the stages in order on one :class:`FrameContext`, and isolates a
stage's exception: it is counted, logged with its traceback once per stage and exception type
(then every ``log_every``-th time), put in the context's ``stage_faults`` (the bus's state, the
dashboard and the API's health show it), the stage's ``on_error`` fills its fields, and the
remaining stages still run. Each stage is timed in thread CPU and wall time, for the
CPU-per-stage figures of the benchmarks and the daemon's status. The daemon's threads run
disjoint slices of one pipeline (:meth:`run_stages`; which slice where: the pipeline spec).
"""

from __future__ import annotations

import logging
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from typing import Any

from gazetable.core.rig import Rig
from gazetable.core.types import FrameSet, GazeRay, TableObject
from gazetable.service.stage import FrameContext, Stage, StageFault
from gazetable.service.store import Store

logger = logging.getLogger(__name__)

RECENT_FAULT_S = 10.0  # a stage that raised within this long counts as failing now (health: degraded)


@dataclass(slots=True)
class StageStats:
    """Counters of one stage."""

    calls: int = 0
    errors: int = 0
    cpu_ns: int = 0
    wall_ns: int = 0
    max_wall_ns: int = 0
    last_error: str = ""
    last_error_s: float = float("-inf")  # time.monotonic() of the last error
    error_kinds: dict[str, int] = field(default_factory=dict)

    def fault(self) -> StageFault:
        return StageFault(self.errors, self.last_error, time.monotonic() - self.last_error_s <= RECENT_FAULT_S)

    def as_dict(self) -> dict[str, Any]:
        n = max(self.calls, 1)
        return {"calls": self.calls, "errors": self.errors, "cpu_ms_mean": self.cpu_ns / n / 1e6,
                "wall_ms_mean": self.wall_ns / n / 1e6, "wall_ms_max": self.max_wall_ns / 1e6,
                "cpu_s_total": self.cpu_ns / 1e9, "last_error": self.last_error}


class Pipeline:
    """Runs stages in order on each FrameSet.

    Args:
        stages: in order (face -> selector -> gaze -> objects -> attention -> episodes -> store -> sinks).
        rig: handed to every stage through the context.
        log_every: after the first, log a repeating stage error only every this many times.
    """

    def __init__(self, stages: Sequence[Stage], *, rig: Rig, log_every: int = 100) -> None:
        names = [s.name for s in stages]
        dupes = sorted({n for n in names if names.count(n) > 1})
        if dupes:
            raise ValueError(f"stage names must be unique; repeated: {dupes}")
        self.stages = list(stages)
        self.rig = rig
        self.log_every = max(1, log_every)
        self.stats: dict[str, StageStats] = {s.name: StageStats() for s in stages}
        self.framesets = 0
        self._closed = False

    def begin(self, frameset: FrameSet, *, session_id: int | None = None, child_code: str | None = None,
              health: dict[str, Any] | None = None) -> FrameContext:
        """The context of one FrameSet, truth stripped, before any stage ran (with the faults so far)."""
        clean = frameset.without_truth()
        ctx = FrameContext(frameset=clean, rig=self.rig, session_id=session_id, child_code=child_code)
        if health:
            ctx.health.update(health)
        ctx.stage_faults.update(self.faults())
        self.framesets += 1
        return ctx

    def run_stages(self, ctx: FrameContext, stages: Sequence[Stage]) -> FrameContext:
        """``stages`` (a slice of this pipeline, in order) on ``ctx``; each timed, errors isolated.

        Different threads may run disjoint slices: each stage's counters have one writer.
        """
        for stage in stages:
            st = self.stats[stage.name]
            c0, w0 = time.thread_time_ns(), time.perf_counter_ns()
            try:
                stage.process(ctx.frameset, ctx)
            except Exception as exc:  # noqa: BLE001 - one stage's bad frame must not stop the loop
                self._stage_error(stage, st, exc, ctx)
            dc, dw = time.thread_time_ns() - c0, time.perf_counter_ns() - w0
            st.calls += 1
            st.cpu_ns += dc
            st.wall_ns += dw
            st.max_wall_ns = max(st.max_wall_ns, dw)
            ctx.stamps_ns[stage.name] = time.monotonic_ns()
        return ctx

    def run(self, frameset: FrameSet, *, session_id: int | None = None, child_code: str | None = None,
            health: dict[str, Any] | None = None) -> FrameContext:
        """One FrameSet through every stage; returns the filled context."""
        ctx = self.begin(frameset, session_id=session_id, child_code=child_code, health=health)
        return self.run_stages(ctx, self.stages)

    def _stage_error(self, stage: Stage, st: StageStats, exc: Exception, ctx: FrameContext) -> None:
        name = stage.name
        st.errors += 1
        kind = type(exc).__name__
        st.error_kinds[kind] = st.error_kinds.get(kind, 0) + 1
        st.last_error = f"{kind}: {exc}"
        st.last_error_s = time.monotonic()
        n = st.error_kinds[kind]
        if n == 1:
            logger.exception("stage %s failed (%s); continuing with the next stage", name, kind)
        elif n % self.log_every == 0:
            logger.warning("stage %s: %d %s errors so far (last: %s)", name, n, kind, exc, exc_info=exc)
        ctx.stage_faults[name] = st.fault()
        on_error = getattr(stage, "on_error", None)
        if on_error is not None:
            try:
                on_error(ctx.frameset, ctx, st.last_error)
            except Exception:  # noqa: BLE001 - the fallback of a failed stage must not stop the loop either
                logger.exception("stage %s: on_error failed", name)

    def faults(self) -> dict[str, StageFault]:
        """The stages that raised so far (errors, the last one, whether recently)."""
        return {name: st.fault() for name, st in self.stats.items() if st.errors}

    def stage_stats(self) -> dict[str, dict[str, Any]]:
        """Per stage: calls, errors, mean CPU and wall ms, total CPU s, last error."""
        return {name: st.as_dict() for name, st in self.stats.items()}

    def close(self, *, skip: Sequence[Stage] = ()) -> None:
        """Close stages in reverse order, except those in ``skip`` (still being run by a thread);
        a failing close is logged, the others still run."""
        if self._closed:
            return
        self._closed = True
        left = {id(st) for st in skip}
        for stage in reversed(self.stages):
            if id(stage) in left:
                continue
            try:
                stage.close()
            except Exception:  # noqa: BLE001
                logger.exception("stage %s failed to close", stage.name)


class StoreStage:
    """Writes each frame's gaze, attention and new episodes to the store (queued, never blocking).

    Objects are written when they change, at most every ``object_period_s``, since the map is
    slow-moving and a row per object per frame would dominate the database.
    """

    name = "store"

    def __init__(self, store: Store, *, session_id: int | None = None, object_period_s: float = 1.0,
                 on_refused: Callable[[str], None] | None = None) -> None:
        self.store = store
        self.session_id = session_id
        self.object_period_ns = int(object_period_s * 1e9)
        self._last_objects_ns = -(1 << 62)
        self._last_objects: dict[str, TableObject] = {}
        self._on_refused = on_refused
        self.written = 0
        self.refused = 0

    def process(self, frameset: FrameSet, ctx: FrameContext) -> None:
        sid = ctx.session_id if ctx.session_id is not None else self.session_id
        if sid is None:
            return  # no session running: nothing is stored
        ok = []
        gaze: GazeRay | None = ctx.gaze
        if gaze is not None:
            ok.append(self.store.add_gaze(sid, gaze))
        if ctx.attention is not None:
            ok.append(self.store.add_attention(sid, ctx.attention))
        for ep in ctx.episodes:
            ok.append(self.store.add_episode(sid, ep))
        if ctx.objects and frameset.t_ref_ns - self._last_objects_ns >= self.object_period_ns:
            changed = [o for o in ctx.objects if self._last_objects.get(o.object_id) != o]
            for o in changed:
                ok.append(self.store.upsert_object(sid, o))
                self._last_objects[o.object_id] = o
            self._last_objects_ns = frameset.t_ref_ns
        n_ok = sum(ok)
        self.written += n_ok
        if n_ok < len(ok):
            self.refused += len(ok) - n_ok
            if self._on_refused is not None and self.store.failure:
                self._on_refused(self.store.failure)

    def close(self) -> None:
        """Nothing to release: the store belongs to the daemon, which flushes and closes it."""
