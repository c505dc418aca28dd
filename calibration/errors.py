"""The one error type of the calibration wizard: what is missing and what to do next.

Every bad input (no board found, too few views, an unconnected sensor, degenerate views, no
valid depth, a child who does not fixate) raises :class:`CalibrationError`; the CLI prints
``what`` and ``todo`` and exits non-zero instead of showing a traceback.
"""

from __future__ import annotations

import logging

logger = logging.getLogger(__name__)


class CalibrationError(ValueError):
    """A calibration step cannot finish; ``what`` says why, ``todo`` what the operator does next."""

    def __init__(self, what: str, *, todo: str, sensor: str | None = None) -> None:
        self.what = what
        self.todo = todo
        self.sensor = sensor
        prefix = f"{sensor}: " if sensor else ""
        super().__init__(f"{prefix}{what} -- what to do: {todo}")
