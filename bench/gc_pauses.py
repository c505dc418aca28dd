"""Cyclic-GC pauses during a benchmark run (``gc.callbacks``): count, p50, max and total per generation.

A collection holds the GIL, so every stage thread waits for it: a full (generation 2) one over
a big heap is a latency spike of its own, which the latency percentiles show only as a tail.
"""

from __future__ import annotations

import gc
import threading
import time
from typing import Any

import numpy as np


class GcPauses:
    """Records every collection's duration between :meth:`start` and :meth:`stop`."""

    def __init__(self) -> None:
        self._t0: dict[int, int] = {}
        self.pauses: list[tuple[int, float]] = []  # (generation, ms)
        self._on = False

    def _cb(self, phase: str, info: dict[str, Any]) -> None:
        tid = threading.get_ident()
        if phase == "start":
            self._t0[tid] = time.perf_counter_ns()
            return
        t0 = self._t0.pop(tid, None)
        if t0 is not None and self._on:
            self.pauses.append((int(info["generation"]), (time.perf_counter_ns() - t0) / 1e6))

    def start(self) -> None:
        self._on = True
        if self._cb not in gc.callbacks:
            gc.callbacks.append(self._cb)

    def stop(self) -> None:
        self._on = False
        if self._cb in gc.callbacks:
            gc.callbacks.remove(self._cb)

    def summary(self) -> dict[str, dict[str, float]]:
        out = {}
        for g in (0, 1, 2):
            d = np.asarray([ms for gen, ms in self.pauses if gen == g], float)
            out[f"gen{g}"] = {"n": int(d.size), "p50_ms": float(np.percentile(d, 50)) if d.size else 0.0,
                              "max_ms": float(d.max()) if d.size else 0.0, "total_ms": float(d.sum())}
        return out

