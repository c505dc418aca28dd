"""Sustained gaze-sample inserts per second through the store's writer thread.

Baseline, in the same process and on the same disk: naive one-commit-per-row inserts of the
same rows with the same pragmas (WAL, synchronous=NORMAL). The need is 30 samples/s (one per
frame at 30 fps); the goal is >= 50x that. Last line: JSON with key ``samples_per_s``.
"""

from __future__ import annotations

import os

os.environ["DEPTHAI_PROTOCOL"] = "usb"
os.environ["DEPTHAI_TELEMETRY"] = "0"

import argparse  # noqa: E402
import json  # noqa: E402
import logging  # noqa: E402
import sqlite3  # noqa: E402
import tempfile  # noqa: E402
import time  # noqa: E402
from pathlib import Path  # noqa: E402

import numpy as np  # noqa: E402

from gazetable.core.types import GazeRay  # noqa: E402
from gazetable.service.store import Store, gaze_row, open_store  # noqa: E402
from gazetable.service.store.store import _GAZE_SQL  # noqa: E402

logger = logging.getLogger(__name__)
NEED_PER_S = 30.0


def make_rays(n: int, *, seed: int) -> list[GazeRay]:
    rng = np.random.default_rng(seed)
    d = rng.normal(size=(n, 3))
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    o = rng.normal([-650.0, 0.0, 300.0], 20.0, size=(n, 3))
    t0 = time.monotonic_ns()
    return [GazeRay(t0 + i * 33_333_333, tuple(o[i]), tuple(d[i]), 0.9, "face_centre", "face", tuple(d[i]),
                    tuple(d[i]), tuple(d[i]), 5.0, "") for i in range(n)]


def bench_writer(store: Store, rays: list[GazeRay]) -> tuple[float, float]:
    """(samples/s from first put to last commit, worst put latency in ms)."""
    sid = store.start_session(table_id="bench")
    worst = 0
    t0 = time.perf_counter()
    for r in rays:
        a = time.perf_counter_ns()
        if not store.add_gaze(sid, r):
            raise RuntimeError(f"row refused: {store.writer_stats()}")
        worst = max(worst, time.perf_counter_ns() - a)
    store.flush(timeout_s=120)
    dt = time.perf_counter() - t0
    store.end_session(sid)
    if store.count("gaze_samples", sid) != len(rays):
        raise RuntimeError("not every sample was stored")
    return len(rays) / dt, worst / 1e6


def bench_naive(path: Path, rays: list[GazeRay]) -> float:
    conn = sqlite3.connect(path, isolation_level=None)
    conn.execute("PRAGMA journal_mode=WAL")
    conn.execute("PRAGMA synchronous=NORMAL")
    sid = 1  # the session the writer benchmark created
    t0 = time.perf_counter()
    for r in rays:
        conn.execute("BEGIN")
        conn.execute(_GAZE_SQL, gaze_row(sid, r))
        conn.execute("COMMIT")
    dt = time.perf_counter() - t0
    conn.close()
    return len(rays) / dt


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--quick", action="store_true", help="fewer rows (done in well under 60 s)")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--dir", type=Path, default=None, help="data directory (default: a temporary one)")
    args = ap.parse_args()
    logging.basicConfig(level=logging.WARNING, format="%(levelname)s %(name)s: %(message)s")
    n_writer, n_naive = (60_000, 3_000) if args.quick else (600_000, 20_000)
    rays = make_rays(n_writer, seed=args.seed)
    with tempfile.TemporaryDirectory() as tmp:
        data = args.dir or Path(tmp)
        store = open_store(data)
        try:
            rate, worst_put_ms = bench_writer(store, rays)
            stats = store.writer_stats()
        finally:
            store.close()
        naive = bench_naive(data / "gazetable.db", rays[:n_naive])
    print(f"writer thread : {rate:12,.0f} samples/s ({n_writer} samples, {stats['commits']} commits, "
          f"worst put {worst_put_ms:.2f} ms)")
    print(f"naive baseline: {naive:12,.0f} samples/s (one commit per row, {n_naive} samples)")
    print(f"ratio vs naive: {rate / naive:.1f}x; vs the 30 Hz need: {rate / NEED_PER_S:,.0f}x (goal >= 50x)")
    print(json.dumps({"samples_per_s": round(rate, 1)}))


if __name__ == "__main__":
    main()
