"""What a pipeline stage is, and the per-FrameSet context stages fill in order.

A stage is a small class with ``name`` and ``process(frameset, ctx)``; it reads what earlier
stages put into ``ctx`` and adds its own results. The runner strips ``Frame.truth`` before any
stage sees a frame, and catches a stage's exception (counting it) so one bad frame never
stops the daemon.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any, Protocol

from gazetable.core.rig import Rig
from gazetable.core.types import (AttentionEstimate, Episode, FaceObservation, FrameSet, GazeRay,
                                  SensorHealth, TableObject)


@dataclass(slots=True)
class FrameContext:
    """Results for one FrameSet, filled stage by stage."""

    frameset: FrameSet
    rig: Rig
    session_id: int | None = None
    child_code: str | None = None
    faces: dict[str, FaceObservation] = field(default_factory=dict)
    selected_sensor: str | None = None
    selection_reason: str = ""
    gaze: GazeRay | None = None
    objects: list[TableObject] = field(default_factory=list)
    attention: AttentionEstimate | None = None
    episodes: list[Episode] = field(default_factory=list)
    health: dict[str, SensorHealth] = field(default_factory=dict)
    extras: dict[str, Any] = field(default_factory=dict)
    # time.monotonic_ns() where the FrameSet went (synchronizer, threads, end of each stage): the
    # latency breakdown of bench/end_to_end.py; a dict store per step costs well under 1 us
    stamps_ns: dict[str, int] = field(default_factory=dict)


class Stage(Protocol):
    """One step of the frame loop."""

    name: str

    def process(self, frameset: FrameSet, ctx: FrameContext) -> None: ...

    def close(self) -> None: ...
