"""The wizard's resumable state: one JSON file in the work folder, rewritten atomically.

It holds the board spec, every accepted detection (so a resumed run never re-detects), the
result summary of each finished step and the paths of what was written. A half-finished run is
resumed by running the wizard again on the same work folder: finished steps are skipped.
"""

from __future__ import annotations

import json
import logging
import os
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from gazetable.calibration.board import BoardSpec
from gazetable.calibration.detect import BoardView
from gazetable.calibration.errors import CalibrationError

logger = logging.getLogger(__name__)

STATE_FORMAT = "gazetable.calibration/1"
STATE_FILE = "calibration_state.json"
STEPS = ("board", "intrinsics", "extrinsics", "verify", "targets", "gaze")


@dataclass(slots=True)
class WizardState:
    """What the wizard has done so far in one work folder."""

    path: Path
    board: BoardSpec = field(default_factory=BoardSpec)
    done: dict[str, dict[str, Any]] = field(default_factory=dict)  # step -> summary
    views: list[BoardView] = field(default_factory=list)

    @staticmethod
    def open(work_dir: str | Path, *, board: BoardSpec | None = None) -> "WizardState":
        """Load the state in ``work_dir`` (creating the folder and a fresh state when absent)."""
        wd = Path(work_dir)
        wd.mkdir(parents=True, exist_ok=True)
        p = wd / STATE_FILE
        if not p.exists():
            return WizardState(p, board or BoardSpec())
        try:
            data = json.loads(p.read_text(encoding="utf-8"))
        except (OSError, json.JSONDecodeError) as exc:
            raise CalibrationError(f"{p}: unreadable state file ({exc})",
                                   todo=f"move {p} away to start over, or restore it from a backup") from None
        if not isinstance(data, dict) or data.get("format") != STATE_FORMAT:
            raise CalibrationError(f"{p}: format: expected {STATE_FORMAT!r}, got {data.get('format') if isinstance(data, dict) else data!r}",
                                   todo="use a fresh work folder for this gazetable version")
        try:
            spec = BoardSpec.from_dict(data["board"], source=f"{p}: board")
            views = [BoardView.from_dict(v) for v in data.get("views", [])]
        except (KeyError, TypeError, ValueError, IndexError) as exc:
            if isinstance(exc, CalibrationError):
                raise
            raise CalibrationError(f"{p}: damaged state ({exc!r})", todo=f"move {p} away to start over") from None
        if board is not None and board != spec:
            raise CalibrationError(f"{p}: this work folder was started with board {spec.to_dict()}, not {board.to_dict()}",
                                   todo="use the same board, or a new work folder")
        done = data.get("done", {})
        return WizardState(p, spec, dict(done) if isinstance(done, dict) else {}, views)

    @property
    def work_dir(self) -> Path:
        return self.path.parent

    def is_done(self, step: str) -> bool:
        return step in self.done

    def views_of(self, *, sensor: str | None = None, kind_prefix: str | None = None) -> list[BoardView]:
        return [v for v in self.views if (sensor is None or v.sensor_id == sensor)
                and (kind_prefix is None or v.view_id.startswith(kind_prefix))]

    def add_views(self, views: list[BoardView]) -> int:
        """Add detections, replacing any earlier one of the same (sensor, view); returns how many."""
        keys = {(v.sensor_id, v.view_id) for v in views}
        self.views = [v for v in self.views if (v.sensor_id, v.view_id) not in keys] + list(views)
        return len(views)

    def mark(self, step: str, summary: dict[str, Any]) -> None:
        if step not in STEPS:
            raise ValueError(f"unknown step {step!r}; steps are {STEPS}")
        self.done[step] = summary
        self.save()

    def forget(self, step: str) -> None:
        """Undo a step and every step after it (their results depend on it)."""
        for s in STEPS[STEPS.index(step):]:
            self.done.pop(s, None)
        self.save()

    def save(self) -> None:
        data = {"format": STATE_FORMAT, "board": self.board.to_dict(), "done": self.done,
                "views": [v.to_dict() for v in self.views]}
        tmp = self.path.with_suffix(".tmp")
        tmp.write_text(json.dumps(data), encoding="utf-8")
        os.replace(tmp, self.path)  # atomic: a crash leaves the old or the new state, never half
