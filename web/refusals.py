"""Refused connections and dropped messages: counted by reason, logged once per peer and reason.

A probe or a hostile page may knock thousands of times; the log says it once per peer and what,
the counts (for the admin's security page and the benchmark) say how often.
"""

from __future__ import annotations

import logging
import threading
from collections import Counter

logger = logging.getLogger(__name__)


class RefusalLog:
    """``<what>: <verb> <detail> from <peer> (<reason>)``, the first time per (peer, reason). Thread-safe."""

    def __init__(self, what: str, *, verb: str = "refused") -> None:
        self.what = what
        self.verb = verb
        self.counts: Counter[str] = Counter()
        self._logged: set[tuple[str, str]] = set()
        self._lock = threading.Lock()

    def refuse(self, peer: str, reason: str, detail: str = "a connection") -> None:
        with self._lock:
            self.counts[reason] += 1
            first = (peer, reason) not in self._logged
            self._logged.add((peer, reason))
        if first:
            logger.warning("%s: %s %s from %s (%s); further ones from this peer are counted, not logged",
                           self.what, self.verb, detail, peer, reason)

    def total(self) -> int:
        with self._lock:
            return sum(self.counts.values())
