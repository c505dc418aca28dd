"""Progress of long work (rendering caches, imports, exports): a bar on a terminal, log lines elsewhere.

On a terminal (stderr is a TTY) a rich progress bar shows the count, the rate and the time
left; anywhere else (systemd, a log file, CI) one INFO line per 10 % goes to the caller's
logger, so a journal shows that the work moves and when it will end.
"""

from __future__ import annotations

import logging
import sys
import time
from types import TracebackType
from typing import Any, TextIO

logger = logging.getLogger(__name__)

LOG_STEP_PERCENT = 10


def _duration(seconds: float) -> str:
    s = int(round(max(seconds, 0.0)))
    if s < 60:
        return f"{s} s"
    m, s = divmod(s, 60)
    if m < 60:
        return f"{m} min {s:02d} s"
    h, m = divmod(m, 60)
    return f"{h} h {m:02d} min"


class Progress:
    """Report ``update(done, total)`` calls of one piece of work.

    Args:
        what: what is being done ("pre-rendering twin scenario demo"); starts every line.
        unit: what is counted ("frames", "rays").
        total: the count at the end, when known up front (``update`` may also give it).
        log: the logger for the non-terminal lines (the caller's, so the line names the module).
        stream: where a terminal bar draws (stderr).
        terminal: force the bar on or off (default: whether ``stream`` is a TTY).
    """

    def __init__(self, what: str, *, unit: str = "frames", total: int | None = None,
                 log: logging.Logger | None = None, stream: TextIO | None = None,
                 terminal: bool | None = None) -> None:
        self.what, self.unit, self.total = what, unit, total
        self.log = log or logger
        self.stream = stream or sys.stderr
        self.terminal = bool(getattr(self.stream, "isatty", lambda: False)()) if terminal is None else terminal
        self.done = 0
        self._t0: float | None = None
        self._next_percent = 0
        self._bar: Any = None
        self._task: Any = None

    def __enter__(self) -> "Progress":
        self._t0 = time.monotonic()
        return self

    def __exit__(self, exc_type: type[BaseException] | None, exc: BaseException | None,
                 tb: TracebackType | None) -> None:
        self.close(failed=exc_type is not None)

    def rate_per_s(self) -> float:
        elapsed = time.monotonic() - self._t0 if self._t0 is not None else 0.0
        return self.done / elapsed if elapsed > 0 else 0.0

    def update(self, done: int, total: int | None = None) -> None:
        """``done`` of ``total`` (or of the total given before) are finished."""
        if self._t0 is None:  # used without ``with``: the clock starts at the first report
            self._t0 = time.monotonic()
        self.done = int(done)
        if total is not None:
            self.total = int(total)
        if self.terminal:
            self._draw()
        else:
            self._log_step()

    def _draw(self) -> None:
        if self._bar is None:
            from rich.console import Console
            from rich.progress import (BarColumn, MofNCompleteColumn, TaskProgressColumn, TextColumn,
                                       TimeRemainingColumn)
            from rich.progress import Progress as RichProgress

            self._bar = RichProgress(TextColumn(self.what), BarColumn(), MofNCompleteColumn(),
                                     TextColumn(f"{self.unit}"), TaskProgressColumn(),
                                     TextColumn("{task.fields[rate]}"), TimeRemainingColumn(),
                                     console=Console(file=self.stream, force_terminal=True), transient=True)
            self._bar.start()
            self._task = self._bar.add_task(self.what, total=self.total, rate="")
        self._bar.update(self._task, completed=self.done, total=self.total, rate=f"{self.rate_per_s():.1f}/s")

    def _log_step(self) -> None:
        if not self.total:
            return
        percent = 100 * self.done // self.total
        if percent < self._next_percent or percent >= 100:  # the end is close()'s line
            return
        self._next_percent = (percent // LOG_STEP_PERCENT + 1) * LOG_STEP_PERCENT
        rate = self.rate_per_s()
        left = (self.total - self.done) / rate if rate > 0 else float("nan")
        eta = f", {_duration(left)} left" if rate > 0 and self.done < self.total else ""
        self.log.info("%s: %d%% (%d/%d %s, %.1f %s/s%s)", self.what, percent, self.done, self.total, self.unit,
                      rate, self.unit, eta)

    def close(self, *, failed: bool = False) -> None:
        """End the bar; one closing line (with the time taken) when there was work."""
        if self._bar is not None:
            self._bar.stop()
            self._bar = None
        if self._t0 is None or self.done == 0:  # nothing was done (e.g. a cache that was there)
            return
        elapsed = time.monotonic() - self._t0
        self.log.info("%s: %s, %d %s in %s (%.1f %s/s)", self.what, "stopped" if failed else "done", self.done,
                      self.unit, _duration(elapsed), self.rate_per_s(), self.unit)
        self._t0 = None
