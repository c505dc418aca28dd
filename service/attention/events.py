"""The in-process way cues and markers reach attention and episodes (ARCHITECTURE.md).

The bus wires Zenoh's ``cue``/``marker`` inputs (and the API, the event box) to one
``EventInbox``; the episode stage drains it once per frame. Thread-safe, bounded (the oldest
events are dropped and counted when a flood arrives), never blocks the caller.
"""

from __future__ import annotations

import logging
import threading
from collections import deque

from gazetable.core.types import Cue, Marker

logger = logging.getLogger(__name__)


class EventInbox:
    """A bounded, thread-safe inbox of cues and markers."""

    def __init__(self, *, maxlen: int = 256) -> None:
        if maxlen < 1:
            raise ValueError(f"EventInbox maxlen must be >= 1, got {maxlen}")
        self._lock = threading.Lock()
        self._cues: deque[Cue] = deque()
        self._markers: deque[Marker] = deque()
        self._maxlen = maxlen
        self.dropped = 0

    def put_cue(self, cue: Cue) -> None:
        """Announce that ``cue.target_id`` was cued (robot or therapist)."""
        if not isinstance(cue, Cue):
            raise TypeError(f"put_cue expects a Cue, got {type(cue).__name__}")
        self._put(self._cues, cue)

    def put_marker(self, marker: Marker) -> None:
        """A trial marker (``reward`` confirms the current fixation for prior learning)."""
        if not isinstance(marker, Marker):
            raise TypeError(f"put_marker expects a Marker, got {type(marker).__name__}")
        self._put(self._markers, marker)

    def _put(self, q: deque, item: Cue | Marker) -> None:
        with self._lock:
            if len(q) >= self._maxlen:
                q.popleft()
                self.dropped += 1
                if self.dropped == 1 or self.dropped % 100 == 0:
                    logger.warning("event inbox full: %s events dropped so far", self.dropped)
            q.append(item)

    def drain(self) -> tuple[list[Cue], list[Marker]]:
        """Everything received so far, in arrival order, each list sorted by time."""
        with self._lock:
            cues, markers = list(self._cues), list(self._markers)
            self._cues.clear()
            self._markers.clear()
        return sorted(cues, key=lambda c: c.t_ns), sorted(markers, key=lambda m: m.t_ns)
