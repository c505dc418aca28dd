"""What a pipeline stage is, and the per-FrameSet context stages fill in order.

A stage is a small class with ``name`` and ``process(frameset, ctx)``; it reads what earlier
stages put into typed fields of ``ctx`` and fills its own. Which stage runs in which thread,
at which period, reading and writing which fields, is declared in
:mod:`gazetable.service.pipeline_spec`. The runner strips ``Frame.truth`` before any stage sees
a frame, and catches a stage's exception (logged, counted, in ``ctx.stage_faults``) so one bad
frame never stops the daemon; a stage with ``on_error`` then says what its fields hold instead.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import Literal, Protocol

import numpy as np

from gazetable.core.rig import Rig
from gazetable.core.types import (AttentionEstimate, Episode, FaceObservation, FrameSet, GazeRay,
                                  SensorHealth, TableObject)

SelectorPhase = Literal["detection", "tracking"]
CheckReason = Literal["", "lost", "past", "periodic"]  # why the selector asked for other cameras


@dataclass(frozen=True, slots=True)
class CameraRun:
    """Which face cameras the face stage ran for one FrameSet, as the selector planned them."""

    ran: tuple[str, ...] = ()
    holding: bool = False  # the tracked camera's frame was late: nothing ran, the selector holds
    check: CheckReason = ""
    deferred: tuple[str, ...] = ()  # a periodic check handed to the face-check worker
    checked: Mapping[str, FaceObservation] = field(default_factory=dict)  # views of an earlier FrameSet's check


@dataclass(frozen=True, slots=True)
class SaliencyMap:
    """A camera's bottom-up saliency (H x W float32 in [0, 1]) as of ``t_ref_ns``."""

    image: np.ndarray
    t_ref_ns: int
    sensor_id: str


@dataclass(frozen=True, slots=True)
class MapLabels:
    """The map points above the table top and, per point, the index of the object box holding it
    (-1: none); made from the map array ``source_mm`` and the objects whose boxes give ``boxes_key``."""

    source_mm: np.ndarray
    points_mm: np.ndarray
    labels: np.ndarray
    boxes_key: tuple
    margin_mm: float


@dataclass(frozen=True, slots=True)
class AttentionMap:
    """Attention over the map: the points, their attended weights, each target's share of the
    weight, and the heatmap of the dashboard's camera (when one is configured)."""

    points_mm: np.ndarray
    weights: np.ndarray
    mass: dict[str, float]
    heatmap: np.ndarray | None = None


@dataclass(frozen=True, slots=True)
class StageFault:
    """A stage that raised: how often so far, the last error, and whether it did so recently."""

    errors: int
    last_error: str
    recent: bool

    def as_dict(self) -> dict[str, object]:
        return {"errors": int(self.errors), "last_error": self.last_error, "recent": bool(self.recent)}


@dataclass(slots=True)
class FrameContext:
    """Results for one FrameSet, filled stage by stage (each field has one writer: the spec checks it)."""

    frameset: FrameSet
    rig: Rig
    session_id: int | None = None
    child_code: str | None = None
    faces: dict[str, FaceObservation] = field(default_factory=dict)
    face_notes: dict[str, str] = field(default_factory=dict)  # per face camera: why it has no (clean) face
    camera_run: CameraRun | None = None
    selected_sensor: str | None = None
    selection_reason: str = ""
    selector_phase: SelectorPhase | None = None
    gaze: GazeRay | None = None
    objects: list[TableObject] = field(default_factory=list)
    map_points_mm: np.ndarray | None = None
    saliency: SaliencyMap | None = None
    map_labels: MapLabels | None = None
    map_age_ms: float | None = None  # FrameSet time since the mapping thread's snapshot was made
    attention: AttentionEstimate | None = None
    attention_map: AttentionMap | None = None
    episodes: list[Episode] = field(default_factory=list)
    health: dict[str, SensorHealth] = field(default_factory=dict)
    stage_faults: dict[str, StageFault] = field(default_factory=dict)
    # time.monotonic_ns() where the FrameSet went (synchronizer, threads, end of each stage): the
    # latency breakdown of bench/end_to_end.py
    stamps_ns: dict[str, int] = field(default_factory=dict)


class Periodic:
    """A stage that updates at most every ``period_s`` of FrameSet time (0: every FrameSet) and
    hands on its last result in between; the pipeline spec sets the period it declares."""

    period_ns: int = 0

    @property
    def period_s(self) -> float:
        return self.period_ns / 1e9

    @period_s.setter
    def period_s(self, value: float) -> None:
        self.period_ns = int(round(value * 1e9))

    def due(self, t_ns: int, last_ns: int | None) -> bool:
        """Whether an update is due at ``t_ns`` after one at ``last_ns`` (time going back: at once)."""
        return last_ns is None or not 0 <= t_ns - last_ns < self.period_ns


class Stage(Protocol):
    """One step of the frame loop.

    Optional: ``on_error(frameset, ctx, error)`` fills the stage's fields when ``process`` raised
    (``error``: the exception's type and message); ``workers()`` lists the threads the stage needs
    (:class:`Worker`), which the pipeline spec starts and the stage's ``close`` ends; a periodic
    stage has a settable ``period_s`` that its spec entry sets.
    """

    name: str

    def process(self, frameset: FrameSet, ctx: FrameContext) -> None: ...

    def close(self) -> None: ...


class Worker(Protocol):
    """A thread's body that a stage needs beside the frame loop (the bus sender, the face checks).

    ``run`` returns once the worker is closed; ``name`` names its thread.
    """

    name: str

    def run(self) -> None: ...
