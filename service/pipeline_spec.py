"""Where every stage of the frame loop runs, at which period, and what it reads and writes.

A :class:`PipelineSpec` lists :class:`StageSpec` entries in execution order. Each names its
stage's thread, its period and the typed :class:`~gazetable.service.stage.FrameContext` fields
it reads and writes; the spec is checked when it is built (a field read that no stage writes,
a field two stages write, a read before the write, a period <= 0: :class:`SpecError` naming the
stages), and this module is the only one that builds the daemon's stage threads:

- ``perception`` (``stage-perception``): takes the newest FrameSets from the synchronizer (at
  most ``sync_backlog`` behind; older ones counted as superseded) and runs its stages;
- ``analysis`` (``stage-analysis``): takes perception's contexts through a
  :class:`~gazetable.service.handoff.LatestSlot` of ``handoff_depth`` (replaced ones counted)
  and runs its stages; before the first that reads a field of the mapping stages it gets the
  newest :class:`~gazetable.service.mapping.MapSnapshot`;
- ``mapping`` (``stage-mapping``): takes the newest context the analysis thread offers (after
  its stages, or with ``map_after_analysis=False`` before that snapshot) and publishes a
  snapshot of what its stages wrote;
- workers: threads a stage asks for (``stage.workers()``: the face checks, the bus sender).

The analysis thread's context and the mapping thread's own context (the fields its stages read
from the other threads copied in) are never shared. Every thread's stages run in list order.
"""

from __future__ import annotations

import dataclasses
import logging
import threading
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from typing import Literal, get_args

from gazetable.service.frame_loops import FrameLoops, LoopHost
from gazetable.service.mapping import MAPPED_FIELDS
from gazetable.service.pipeline import Pipeline
from gazetable.service.stage import Stage, Worker
from gazetable.service.synchronizer import SyncPolicy, Synchronizer

logger = logging.getLogger(__name__)

ThreadName = Literal["perception", "analysis", "mapping"]
PERCEPTION: ThreadName = "perception"
ANALYSIS: ThreadName = "analysis"
MAPPING: ThreadName = "mapping"
# FrameContext fields the stages fill (the runner gives every stage frameset, rig, session_id,
# child_code, health, stage_faults and stamps_ns)
Field = Literal["faces", "face_notes", "camera_run", "selected_sensor", "selection_reason", "selector_phase",
                "gaze", "objects", "map_points_mm", "saliency", "map_labels", "attention", "attention_map",
                "episodes"]
FIELDS: frozenset[str] = frozenset(get_args(Field))


class SpecError(ValueError):
    """A pipeline spec that cannot run; the message names every stage and field at fault."""


@dataclass(frozen=True)
class StageSpec:
    """One stage: its thread, its period and the context fields it reads and writes.

    ``reads``: fields it needs (some earlier stage must write them); ``may_read``: fields it
    uses when some stage writes them (the store and bus sinks); ``period_s``: None runs it on
    every FrameSet its thread takes, a number > 0 sets a periodic stage's update period.
    """

    stage: Stage
    thread: ThreadName
    reads: tuple[Field, ...] = ()
    writes: tuple[Field, ...] = ()
    may_read: tuple[Field, ...] = ()
    period_s: float | None = None

    @property
    def name(self) -> str:
        return self.stage.name


@dataclass(frozen=True)
class PipelineSpec:
    """The frame loop: stages in execution order and how the threads between them hand over.

    Args:
        stages: in execution order (each thread runs its own in this order).
        sync_backlog: FrameSets the perception thread may lag behind the newest (0: always the newest).
        handoff_depth: perception contexts kept for the analysis thread (1: only the newest).
        sync_wait_for: the synchronizer's policy (``"reference"``: decide on the tracked face
            camera's frame; ``"all"``: wait for every sensor).
        map_after_analysis: the mapping thread gets a FrameSet after all its analysis stages
            (True) or before the first that reads the map snapshot (False).
        nice: nice increments by thread kind (``"capture"``, ``"mapping"``).
        gc_freeze: freeze the start-up heap out of the cyclic GC (:func:`~gazetable.service.mapping.freeze_heap`).
    """

    stages: tuple[StageSpec, ...]
    sync_backlog: int = 2
    handoff_depth: int = 2
    sync_wait_for: SyncPolicy = "reference"
    map_after_analysis: bool = True
    nice: Mapping[str, int] = field(default_factory=dict)
    gc_freeze: bool = True

    def __post_init__(self) -> None:
        object.__setattr__(self, "stages", tuple(self.stages))
        problems = _problems(self)
        if problems:
            raise SpecError("pipeline spec refused: " + "; ".join(problems))
        for s in self.stages:  # the spec's period is the stage's (None: every FrameSet)
            if hasattr(s.stage, "period_s"):
                s.stage.period_s = s.period_s or 0.0  # type: ignore[attr-defined]

    def stages_in(self, thread: ThreadName) -> list[Stage]:
        return [s.stage for s in self.stages if s.thread == thread]

    @property
    def threads(self) -> tuple[ThreadName, ...]:
        """The stage threads this spec runs (perception and analysis always; mapping when it has stages)."""
        return (PERCEPTION, ANALYSIS) + ((MAPPING,) if self.stages_in(MAPPING) else ())

    def with_thread(self, old: ThreadName, new: ThreadName) -> "PipelineSpec":
        """The same spec with ``old``'s stages moved to ``new`` (e.g. the mapping stages inline)."""
        moved = tuple(dataclasses.replace(s, thread=new) if s.thread == old else s for s in self.stages)
        return dataclasses.replace(self, stages=moved)

    def snapshot_point(self) -> int:
        """How many analysis stages run before the first one that reads a mapped field."""
        mapped = {f for s in self.stages if s.thread == MAPPING for f in s.writes}
        analysis = [s for s in self.stages if s.thread == ANALYSIS]
        return next((i for i, s in enumerate(analysis) if mapped & {*s.reads, *s.may_read}), len(analysis))

    def mapping_inputs(self) -> tuple[str, ...]:
        """The fields mapping stages read that stages of other threads write (copied into its context)."""
        own = {f for s in self.stages if s.thread == MAPPING for f in s.writes}
        return tuple(dict.fromkeys(f for s in self.stages if s.thread == MAPPING
                                   for f in (*s.reads, *s.may_read) if f not in own))

    def describe(self) -> list[str]:
        """One line per stage: thread, period, reads, writes (logged at start)."""
        return [f"{s.name}: {s.thread}, {'every FrameSet' if s.period_s is None else f'every {s.period_s:g} s'}; "
                f"reads {', '.join(s.reads + s.may_read) or '-'}; writes {', '.join(s.writes) or '-'}"
                for s in self.stages]


def _problems(spec: PipelineSpec) -> list[str]:
    out: list[str] = []
    names = [s.name for s in spec.stages]
    out += [f"two stages are named {n}" for n in sorted({n for n in names if names.count(n) > 1})]
    if spec.sync_backlog < 0 or spec.handoff_depth < 1:
        out.append(f"sync_backlog must be >= 0 and handoff_depth >= 1, "
                   f"got {spec.sync_backlog} and {spec.handoff_depth}")
    writer: dict[str, StageSpec] = {}
    for s in spec.stages:
        if s.thread not in get_args(ThreadName):
            out.append(f"stage {s.name}: thread {s.thread!r} is not one of {', '.join(get_args(ThreadName))}")
        if s.period_s is not None and not s.period_s > 0:
            out.append(f"stage {s.name}: period_s must be > 0 (None: every FrameSet), got {s.period_s}")
        if s.period_s is not None and not hasattr(s.stage, "period_s"):
            out.append(f"stage {s.name}: it has no period to set (it runs on every FrameSet of its thread)")
        unknown = sorted(set(s.reads + s.writes + s.may_read) - FIELDS)
        if unknown:
            out.append(f"stage {s.name}: unknown context field(s) {', '.join(unknown)}")
        if s.thread == MAPPING and set(s.writes) - set(MAPPED_FIELDS):
            out.append(f"stage {s.name}: in the mapping thread it may write only {', '.join(MAPPED_FIELDS)}, "
                       f"not {', '.join(sorted(set(s.writes) - set(MAPPED_FIELDS)))}")
        for f in s.writes:
            if f in writer:
                out.append(f"field {f} is written by two stages: {writer[f].name} and {s.name}")
            else:
                writer[f] = s
    order = _order(spec)
    for s in spec.stages:
        for f in s.reads:
            w = writer.get(f)
            if w is None:
                out.append(f"stage {s.name} reads {f}, which no stage writes")
            elif not order(w, s):
                out.append(f"stage {s.name} ({s.thread}) reads {f} before stage {w.name} ({w.thread}) writes it")
    return out


def _order(spec: PipelineSpec) -> Callable[[StageSpec, StageSpec], bool]:
    """Whether a field ``writer`` fills reaches ``reader`` in this spec's threads."""
    pos = {id(s): i for i, s in enumerate(spec.stages)}
    analysis = [s for s in spec.stages if s.thread == ANALYSIS]
    fed = len(analysis) if spec.map_after_analysis else spec.snapshot_point()
    before_feed = {id(s) for s in analysis[:fed]}

    def reaches(writer: StageSpec, reader: StageSpec) -> bool:
        w, r = writer.thread, reader.thread
        if w == r:
            return pos[id(writer)] < pos[id(reader)]
        if r == PERCEPTION:
            return False
        if r == ANALYSIS:
            return w in (PERCEPTION, MAPPING)  # mapped fields come with the snapshot
        return w == PERCEPTION or id(writer) in before_feed  # the mapping thread copies them in
    return reaches


HEAVY_PERIOD_S = 0.2  # objects, map and saliency: the table changes slowly, the gaze path keeps its 30 Hz


def perception_stages(*, face: Stage, selector: Stage, gaze: Stage) -> list[StageSpec]:
    """Face -> selector in perception, gaze with the analysis stages (the slower half has the time)."""
    return [
        StageSpec(face, PERCEPTION, writes=("faces", "face_notes", "camera_run")),
        StageSpec(selector, PERCEPTION, reads=("faces", "camera_run"),
                  writes=("selected_sensor", "selection_reason", "selector_phase")),
        StageSpec(gaze, ANALYSIS, reads=("faces", "selected_sensor", "selection_reason"), writes=("gaze",)),
    ]


def table_stages(*, face: Stage, selector: Stage, gaze: Stage, objects: Stage, map_: Stage, saliency: Stage,
                 map_labels: Stage, attention: Stage, episodes: Stage,
                 heavy_period_s: float = HEAVY_PERIOD_S) -> list[StageSpec]:
    """The table's perception and attention: face -> selector in perception; gaze, attention and
    episodes in analysis; objects, map, saliency and map labels in mapping at ``heavy_period_s``."""
    return [
        *perception_stages(face=face, selector=selector, gaze=gaze),
        StageSpec(objects, MAPPING, period_s=heavy_period_s, writes=("objects",)),
        StageSpec(map_, MAPPING, period_s=heavy_period_s, reads=("gaze",), writes=("map_points_mm",)),
        StageSpec(saliency, MAPPING, period_s=heavy_period_s, writes=("saliency",)),
        StageSpec(map_labels, MAPPING, reads=("objects", "map_points_mm"), writes=("map_labels",)),
        StageSpec(attention, ANALYSIS, reads=("gaze", "objects"), may_read=("saliency", "map_labels"),
                  writes=("attention", "attention_map")),
        StageSpec(episodes, ANALYSIS, reads=("attention", "objects"), writes=("episodes",)),
    ]


def observation_stages(*, gaze_source: Stage, saliency: Stage, attention: Stage, episodes: Stage) -> list[StageSpec]:
    """Attention on a gaze source that also gives the objects (the twin's truth), all in analysis."""
    return [
        StageSpec(gaze_source, ANALYSIS, writes=("gaze", "objects")),
        StageSpec(saliency, ANALYSIS, writes=("saliency",)),
        StageSpec(attention, ANALYSIS, reads=("gaze", "objects"), may_read=("saliency",),
                  writes=("attention", "attention_map")),
        StageSpec(episodes, ANALYSIS, reads=("attention", "objects"), writes=("episodes",)),
    ]


def store_stage(stage: Stage) -> StageSpec:
    """The store sink: what there is of gaze, objects, attention and episodes."""
    return StageSpec(stage, ANALYSIS, may_read=("gaze", "objects", "attention", "episodes"))


def bus_stage(stage: Stage) -> StageSpec:
    """The bus sink: gaze, attention, episodes, objects and the tracking camera, as there are."""
    return StageSpec(stage, ANALYSIS, may_read=("gaze", "objects", "selected_sensor", "selection_reason",
                                                "attention", "episodes"))


class StageThreads:
    """The stage threads and workers of one spec (:func:`build`), started and joined by the daemon."""

    def __init__(self, spec: PipelineSpec, loops: FrameLoops, workers: Sequence[Worker]) -> None:
        self.spec = spec
        self.loops = loops
        bodies = {PERCEPTION: loops.perception, ANALYSIS: loops.analysis, MAPPING: loops.mapping}
        self.stage_threads = [threading.Thread(target=loops.guarded, args=(bodies[t],), name=f"stage-{t}",
                                               daemon=True) for t in spec.threads]
        self.worker_threads = start_workers(workers, start=False)

    def start(self, *, idle_wait_s: float) -> None:
        """Start the workers, then the stage threads (each waits at most ``idle_wait_s`` between beats)."""
        self.loops.idle_wait_s = idle_wait_s
        for t in [*self.worker_threads, *self.stage_threads]:
            t.start()

    def join(self, timeout_s: Callable[[], float]) -> list[Stage]:
        """Stop the loops and join them (``timeout_s()``: time left); the stages of a thread still
        running (stuck inside a stage), which must not be closed under it."""
        self.loops.stop()
        for t in self.stage_threads:
            t.join(timeout_s())
        stuck = [t for t, th in zip(self.spec.threads, self.stage_threads) if th.is_alive()]
        return [st for t in stuck for st in self.spec.stages_in(t)]

    def join_workers(self, timeout_s: Callable[[], float]) -> None:
        """After the stages closed (which ends their workers)."""
        for t in self.worker_threads:
            t.join(timeout_s())

    @property
    def threads(self) -> list[threading.Thread]:
        return [*self.stage_threads, *self.worker_threads]


def build(spec: PipelineSpec, *, pipeline: Pipeline, synchronizer: Synchronizer, host: LoopHost) -> StageThreads:
    """The stage threads and workers of ``spec`` around ``pipeline`` (:meth:`StageThreads.start` starts them)."""
    ids = synchronizer.sensor_ids
    table_depth = [sp.sensor_id for sp in pipeline.rig.by_role("table_depth") if sp.sensor_id in ids]
    loops = FrameLoops(pipeline=pipeline, synchronizer=synchronizer, host=host,
                       perception=spec.stages_in(PERCEPTION), analysis=spec.stages_in(ANALYSIS),
                       snapshot_at=spec.snapshot_point(), mapping=spec.stages_in(MAPPING),
                       mapping_inputs=spec.mapping_inputs(), map_after_analysis=spec.map_after_analysis,
                       sync_backlog=spec.sync_backlog, handoff_depth=spec.handoff_depth, gc_freeze=spec.gc_freeze,
                       mapping_nice=int(spec.nice.get(MAPPING, 0)), table_depth_ids=table_depth)
    workers = [w for s in spec.stages for w in getattr(s.stage, "workers", lambda: ())()]
    return StageThreads(spec, loops, workers)


def start_workers(workers: Sequence[Worker], *, start: bool = True) -> list[threading.Thread]:
    """One thread per worker, named after it (started unless ``start=False``): offline users of a
    stage with workers (benchmarks) start them here too."""
    threads = [threading.Thread(target=w.run, name=w.name, daemon=True) for w in workers]
    if start:
        for t in threads:
            t.start()
    return threads
