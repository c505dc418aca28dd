"""The selector's periodic checks of the other face cameras, run beside the perception thread.

While tracking, the selector asks every ``check_period`` FrameSets whether another camera sees
the face clearly better. Run inline, such a check doubles that FrameSet's face stage (a second
MediaPipe pass, ~10-15 ms), and on two cores every FrameSet behind it then waits: the checks
were most of the perception thread's slow FrameSets. Here they run in one worker thread
("face-check") on the same frames, and their observations reach the selector with a later
FrameSet, which may then switch cameras from the FrameSet after. A lost face, or a head turned
past the tracked camera's limit, still runs the other cameras inline (the switch cannot wait).
The worker's thread is started by the pipeline spec (a :class:`~gazetable.service.stage.Worker`
of the face stage).

One request at a time: a check asked for while the worker is busy replaces the one waiting
(the newest frames matter), and is counted.
"""

from __future__ import annotations

import logging
import threading
from collections.abc import Callable, Sequence
from dataclasses import dataclass

from gazetable.core.types import FaceObservation, Frame, FrameSet

logger = logging.getLogger(__name__)

Observe = Callable[[str, Frame], "tuple[FaceObservation | None, str]"]


@dataclass(frozen=True, slots=True)
class CheckResult:
    """One camera's view from a background check of the FrameSet at ``t_ref_ns``."""

    sensor_id: str
    t_ref_ns: int
    observation: FaceObservation | None
    note: str


class BackgroundChecks:
    """A worker that runs ``observe`` on the cameras of a check request, in its own thread (``name``)."""

    def __init__(self, observe: Observe, *, name: str = "face-check") -> None:
        self.name = name
        self._observe = observe
        self._cv = threading.Condition()
        self._request: tuple[tuple[str, ...], FrameSet] | None = None
        self._results: list[CheckResult] = []
        self._busy = False
        self._closed = False
        self.submitted = 0
        self.replaced = 0  # requests dropped for a newer one before the worker took them
        self.done = 0
        self.errors = 0

    def submit(self, sensor_ids: Sequence[str], frameset: FrameSet) -> None:
        """Check ``sensor_ids`` on their frames in ``frameset`` (never blocks)."""
        ids = tuple(s for s in sensor_ids if s in frameset.frames)
        if not ids:
            return
        with self._cv:
            if self._closed:
                return
            if self._request is not None:
                self.replaced += 1
            self._request = (ids, frameset)
            self.submitted += 1
            self._cv.notify()

    def take(self) -> list[CheckResult]:
        """The results finished since the last call (oldest first)."""
        with self._cv:
            out, self._results = self._results, []
        return out

    @property
    def busy(self) -> bool:
        with self._cv:
            return self._busy or self._request is not None

    def wait_idle(self, timeout_s: float = 2.0) -> bool:
        """Block until no request is waiting or running (tests, offline benchmarks)."""
        with self._cv:
            return self._cv.wait_for(lambda: not self._busy and self._request is None, timeout=timeout_s)

    def close(self) -> None:
        """No more requests; the worker ends once the check it is running (if any) is done."""
        with self._cv:
            self._closed = True
            self._request = None
            self._cv.notify_all()

    def stats(self) -> dict[str, int]:
        with self._cv:
            return {"submitted": self.submitted, "replaced": self.replaced, "done": self.done, "errors": self.errors}

    def run(self) -> None:
        """The worker's body: one request at a time until closed."""
        while True:
            with self._cv:
                self._cv.wait_for(lambda: self._closed or self._request is not None)
                if self._closed:
                    return
                assert self._request is not None
                ids, fs = self._request
                self._request, self._busy = None, True
            results = []
            for sid in ids:
                try:
                    obs, note = self._observe(sid, fs.frames[sid])
                except Exception as exc:  # noqa: BLE001 - a bad frame must not end the checks
                    logger.exception("%s: background check failed on frame %s", sid, fs.frames[sid].seq)
                    obs, note = None, f"face stage error: {exc}"
                    with self._cv:
                        self.errors += 1
                results.append(CheckResult(sid, fs.t_ref_ns, obs, note))
            with self._cv:
                self._results.extend(results)
                self._busy = False
                self.done += 1
                self._cv.notify_all()
