"""Pacing a replay by its consumer: every FrameSet processed, as fast as the pipeline takes it.

A replay that is not paced at the recorded timing would otherwise run ahead of the pipeline,
and the daemon, built to stay current, supersedes the FrameSets it cannot take. With a
:class:`ConsumerPace` the replay holds each frame until the consumer has finished the FrameSets
up to ``lead_ns`` (in the replay's stamp time) before it; the daemon reports each FrameSet it
finished with :meth:`ConsumerPace.done`. A consumer that makes no progress for ``give_up_s``
is no longer waited for (frames flow again, so a dead pipeline cannot hang the replay).
"""

from __future__ import annotations

import logging
import threading
import time

logger = logging.getLogger(__name__)


class ConsumerPace:
    """Thread-safe: :meth:`wait` runs in the replay's capture thread, :meth:`done` in the consumer's."""

    def __init__(self, *, lead_ns: int, give_up_s: float = 30.0) -> None:
        if lead_ns <= 0:
            raise ValueError(f"pace lead must be > 0 ns, got {lead_ns}")
        self.lead_ns = int(lead_ns)
        self.give_up_s = float(give_up_s)
        self._cv = threading.Condition()
        self._done_ns: int | None = None
        self._first_ns: int | None = None
        self._progress_s = time.monotonic()
        self.holding = False  # the last wait timed out: the consumer held the replay back
        self.gave_up = 0

    def done(self, t_ns: int) -> None:
        """The consumer finished the FrameSet of stamp ``t_ns``."""
        with self._cv:
            self._done_ns = t_ns if self._done_ns is None else max(self._done_ns, t_ns)
            self._progress_s = time.monotonic()
            self._cv.notify_all()

    def wait(self, t_ns: int, timeout_s: float) -> bool:
        """Whether frames stamped ``t_ns`` may go now (waiting up to ``timeout_s`` for the consumer)."""
        end = time.monotonic() + timeout_s
        with self._cv:
            if self._first_ns is None:
                self._first_ns = t_ns
            while True:
                base = self._done_ns if self._done_ns is not None else self._first_ns
                now = time.monotonic()
                if t_ns <= base + self.lead_ns:
                    self.holding = False
                    return True
                if now - self._progress_s > self.give_up_s:
                    self.gave_up += 1
                    if self.gave_up == 1:
                        logger.warning("replay pace: no FrameSet finished for %.0f s; no longer waiting for it",
                                       self.give_up_s)
                    self.holding = False
                    return True
                if now >= end:
                    self.holding = True
                    return False
                self._cv.wait(end - now)
