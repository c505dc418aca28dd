"""What joins the daemon's stage threads: a "latest" handoff and liveness beats.

The frame loop runs in several threads (pipeline_spec.py: perception, analysis, mapping), so on
two cores throughput is limited by the slowest rather than the sum. Between two of them sits a
:class:`LatestSlot`: the producer never waits, and a context the consumer had no time for is
replaced by the newer one and counted (never dropped silently), so a consumer that falls
behind works on fresh data and latency stays bounded. ``depth`` > 1 keeps the newest few
instead of one: a second place absorbs a slow analysis FrameSet instead of dropping the one
behind it, at the cost of at most one period of extra latency. The mapping thread is fed
through a depth-1 slot: it only ever wants the newest FrameSet.

:class:`Heartbeats` says whether every thread has come round its loop recently; the daemon
sends systemd's WATCHDOG only then, so a stage hung in any thread silences it.
"""

from __future__ import annotations

import collections
import logging
import threading
import time
from typing import Generic, TypeVar

logger = logging.getLogger(__name__)

T = TypeVar("T")


class LatestSlot(Generic[T]):
    """Holds the newest ``depth`` items; :meth:`put` on a full slot replaces the oldest (counted in
    ``replaced``); :meth:`take` hands them out oldest first, so their order is kept."""

    def __init__(self, *, depth: int = 1) -> None:
        if depth < 1:
            raise ValueError(f"LatestSlot depth must be >= 1, got {depth}")
        self._cv = threading.Condition()
        self._items: collections.deque[T] = collections.deque()
        self.depth = int(depth)
        self._closed = False
        self.put_count = 0
        self.taken = 0
        self.replaced = 0

    def put(self, item: T) -> bool:
        """Offer ``item`` (never blocks); True if it replaced one the consumer had not taken."""
        with self._cv:
            replaced = len(self._items) >= self.depth
            if replaced:
                self._items.popleft()
                self.replaced += 1
            self.put_count += 1
            self._items.append(item)
            self._cv.notify()
        return replaced

    def take(self, timeout_s: float) -> T | None:
        """The oldest item kept, or None after ``timeout_s`` (or at once when closed and empty)."""
        end = time.monotonic() + timeout_s
        with self._cv:
            while not self._items and not self._closed:
                left = end - time.monotonic()
                if left <= 0:
                    return None
                self._cv.wait(left)
            if not self._items:
                return None
            self.taken += 1
            return self._items.popleft()

    def close(self) -> None:
        """No more items will come; :meth:`take` still hands out the last one."""
        with self._cv:
            self._closed = True
            self._cv.notify_all()

    @property
    def closed(self) -> bool:
        with self._cv:
            return self._closed and not self._items

    def stats(self) -> dict[str, int]:
        with self._cv:
            return {"put": self.put_count, "taken": self.taken, "replaced": self.replaced,
                    "pending": len(self._items)}


class Heartbeats:
    """Last loop time of each named thread; :meth:`fresh` when all beat within ``stale_s``."""

    def __init__(self, names: tuple[str, ...] | list[str], *, stale_s: float) -> None:
        if not names:
            raise ValueError("Heartbeats needs at least one thread name")
        self.stale_s = float(stale_s)
        now = time.monotonic()
        self._last: dict[str, float] = {n: now for n in names}  # a starting thread counts as alive

    def beat(self, name: str) -> None:
        self._last[name] = time.monotonic()  # one writer per key; a float store is atomic under the GIL

    def fresh(self) -> bool:
        now = time.monotonic()
        return all(now - t <= self.stale_s for t in self._last.values())

    def ages_s(self) -> dict[str, float]:
        """Seconds since each thread's last beat (status, and the log when one hangs)."""
        now = time.monotonic()
        return {n: now - t for n, t in self._last.items()}
