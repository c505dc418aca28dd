"""The bus's sender: what the frame loop (and the event box) publishes waits in bounded queues here.

Gaze and attention, one message per frame each, wait in queues of ``lossy_depth`` that drop the
oldest and count it: a late estimate is worth less than the next one. Episodes, objects,
health and markers wait in one queue that never drops; past ``backlog_warn`` messages it logs a
warning (the link is backed up) and keeps them. One worker thread (``bus-send``, started by the
pipeline spec) publishes them in the order they came, so a BLOCK-mode put waiting on a
congested link holds up only this thread, never the 30 Hz stages.
"""

from __future__ import annotations

import collections
import functools
import itertools
import logging
import threading
import time
from collections.abc import Callable, Sequence

from gazetable.core.types import AttentionEstimate, Episode, GazeRay, Marker, SensorHealth, TableObject
from gazetable.service.bus.node import TableBus

logger = logging.getLogger(__name__)

LOSSY_KEYS = ("gaze", "attention")
LOSSLESS_KEYS = ("episodes", "objects", "health", "marker")

_Item = tuple[int, str, Callable[[], None]]


class BusSender:
    """Queues publishes (never blocking the caller) and sends them from one worker thread."""

    name = "bus-send"

    def __init__(self, bus: TableBus, *, lossy_depth: int = 4, backlog_warn: int = 1000, drain_s: float = 1.0) -> None:
        if lossy_depth < 1 or backlog_warn < 1:
            raise ValueError(f"bus sender: lossy_depth and backlog_warn must be >= 1, "
                             f"got {lossy_depth} and {backlog_warn}")
        self.bus = bus
        self.backlog_warn = int(backlog_warn)
        self.drain_s = float(drain_s)
        self._cv = threading.Condition()
        self._lossy: dict[str, collections.deque[_Item]] = {k: collections.deque(maxlen=lossy_depth)
                                                             for k in LOSSY_KEYS}
        self._sure: collections.deque[_Item] = collections.deque()
        self._seq = itertools.count()
        self._closed = False
        self._drain_until = 0.0
        self._warned = False
        self.sent: dict[str, int] = {k: 0 for k in (*LOSSY_KEYS, *LOSSLESS_KEYS)}
        self.dropped: dict[str, int] = {k: 0 for k in LOSSY_KEYS}
        self.refused = 0  # offered after close
        self.errors = 0
        self.max_backlog = 0

    # -- what callers use (never blocks) -------------------------------------------------------
    def gaze(self, ray: GazeRay) -> None:
        self._put("gaze", functools.partial(self.bus.publish_gaze, ray))

    def attention(self, est: AttentionEstimate) -> None:
        self._put("attention", functools.partial(self.bus.publish_attention, est))

    def episode(self, episode: Episode) -> None:
        self._put("episodes", functools.partial(self.bus.publish_episode, episode))

    def objects(self, objects: Sequence[TableObject], *, t_ns: int) -> None:
        self._put("objects", functools.partial(self.bus.publish_objects, list(objects), t_ns=t_ns))

    def health(self, health: SensorHealth) -> None:
        self._put("health", functools.partial(self.bus.publish_health, health))

    def marker(self, marker: Marker) -> None:
        self._put("marker", functools.partial(self.bus.publish_marker, marker))

    def _put(self, key: str, send: Callable[[], None]) -> None:
        with self._cv:
            if self._closed:
                self.refused += 1
                logger.warning("bus sender closed: %s message not sent", key)
                return
            item = (next(self._seq), key, send)
            q = self._lossy.get(key)
            if q is not None:
                if len(q) == q.maxlen:
                    self.dropped[key] += 1  # the deque drops the oldest on append
                q.append(item)
            else:
                self._sure.append(item)
                n = len(self._sure)
                self.max_backlog = max(self.max_backlog, n)
                if n >= self.backlog_warn and not self._warned:
                    self._warned = True
                    logger.warning("bus link backed up: %d episode/object/health/marker messages waiting "
                                   "(kept, none dropped)", n)
                elif self._warned and n < self.backlog_warn // 2:
                    self._warned = False
            self._cv.notify()

    # -- the worker ----------------------------------------------------------------------------
    def _next(self) -> _Item | None:
        """The oldest waiting message (the lossless queue's and the lossy queues' heads compared)."""
        heads = [q for q in (self._sure, *self._lossy.values()) if q]
        return min(heads, key=lambda q: q[0][0]).popleft() if heads else None

    def run(self) -> None:
        """Send until closed; on close, what is still waiting for up to ``drain_s``."""
        while True:
            with self._cv:
                item = self._next()
                while item is None and not self._closed:
                    self._cv.wait()
                    item = self._next()
                if item is None or (self._closed and time.monotonic() > self._drain_until):
                    left = self._waiting() + (item is not None)
                    if left:
                        logger.warning("bus sender closed with %d message(s) unsent", left)
                    return
            _, key, send = item
            try:
                send()
                self.sent[key] += 1
            except Exception:  # noqa: BLE001 - one failed put (a closing session) must not end the sender
                self.errors += 1
                if self.errors == 1 or self.errors % 100 == 0:
                    logger.exception("bus: publishing %s failed (%d failures so far)", key, self.errors)

    def close(self) -> None:
        """No more messages; the worker sends what waits (for up to ``drain_s``) and ends."""
        with self._cv:
            if not self._closed:
                self._closed = True
                self._drain_until = time.monotonic() + self.drain_s
            self._cv.notify_all()

    def _waiting(self) -> int:
        return len(self._sure) + sum(len(q) for q in self._lossy.values())

    def stats(self) -> dict[str, object]:
        """Sent and dropped per key, messages waiting, the longest lossless backlog, refused, failed."""
        with self._cv:
            return {"sent": dict(self.sent), "dropped": dict(self.dropped), "pending": self._waiting(),
                    "max_backlog": self.max_backlog, "refused": self.refused, "errors": self.errors}
