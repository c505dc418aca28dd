"""Soak: the end-to-end daemon on a looped twin replay, watching for memory, fd and thread leaks.

The daemon is wired exactly as in ``bench/end_to_end.py`` (capture threads, synchronizer, all
stages, store, Zenoh bus with a subscriber in another process) and runs on a pre-rendered
session looped many times. Every few seconds this process samples its RSS (``/proc/self/status``
VmRSS), open file descriptors (``/proc/self/fd``) and OS threads (``/proc/self/task``, so native
threads of MediaPipe/Zenoh count too). Growth is measured from the end of a warm-up (models
loaded, caches and the store's pages filled) to the end: RSS as the median of the last quarter
of samples over the median of the first post-warm-up quarter (one GC pause or allocator spike
does not decide it). Baseline: the same figures of the warm-up itself, for the ratio. Then the
daemon is started and stopped ``--restarts`` more times in this process (short runs): fds and
OS threads after each stop show whether a start leaks (the first start loads runtimes that stay).

Last line: JSON with ``rss_growth_share``, ``fd_growth``, ``thread_growth``.
"""

from __future__ import annotations

import os

os.environ["DEPTHAI_PROTOCOL"] = "usb"
os.environ["DEPTHAI_TELEMETRY"] = "0"
os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")  # as the service's entry point (gazetable.cli)

import argparse  # noqa: E402
import json  # noqa: E402
import logging  # noqa: E402
import sys  # noqa: E402
from pathlib import Path  # noqa: E402

import numpy as np  # noqa: E402

sys.path.insert(0, str(Path(__file__).resolve().parent))
import end_to_end as e2e  # noqa: E402

logger = logging.getLogger("bench.soak")


def rss_kib(field: str = "RssAnon") -> int:
    """Resident memory in KiB: ``RssAnon`` (heap and other private memory, where leaks show;
    mapped model and library files are page cache) or ``VmRSS`` (everything)."""
    with open("/proc/self/status") as f:
        for line in f:
            if line.startswith(field + ":"):
                return int(line.split()[1])
    raise RuntimeError(f"/proc/self/status has no {field} line")


def fd_count() -> int:
    return len(os.listdir("/proc/self/fd"))


def thread_count() -> int:
    return len(os.listdir("/proc/self/task"))


def growth(samples: np.ndarray, warmup_s: float) -> dict[str, float]:
    """Growth figures from rows (elapsed_s, rss_kib, fds, threads) after ``warmup_s``."""
    post = samples[samples[:, 0] >= warmup_s]
    if len(post) < 4:
        raise RuntimeError(f"soak: only {len(post)} samples after the warm-up; run longer")
    q = max(1, len(post) // 4)
    first, last = post[:q], post[-q:]
    rss0, rss1 = float(np.median(first[:, 1])), float(np.median(last[:, 1]))
    slope = float(np.polyfit(post[:, 0], post[:, 1], 1)[0]) * 3600.0 / 1024.0  # MiB per hour
    return {"rss_start_mib": rss0 / 1024, "rss_end_mib": rss1 / 1024, "rss_growth_share": (rss1 - rss0) / rss0,
            "rss_slope_mib_per_h": slope, "fd_growth": int(last[-1, 2] - first[0, 2]),
            "thread_growth": int(last[-1, 3] - first[0, 3]), "rss_max_mib": float(post[:, 1].max()) / 1024}


def restarts(session: Path, *, rig_path: str | None, n: int, first: tuple[int, int, int]) -> list[tuple[int, int]]:
    """Start and stop the daemon ``n`` more times; (fds, threads) after each stop, printed."""
    out = [(first[1], first[2])]
    for i in range(n):
        e2e.run_daemon(session, rig_path=rig_path, seconds=3.0, warmup_s=3.0)
        out.append((fd_count(), thread_count()))
        print(f"restart {i + 1}: after stop fds {out[-1][0]} ({out[-1][0] - out[-2][0]:+d}), "
              f"threads {out[-1][1]} ({out[-1][1] - out[-2][1]:+d})")
    return out


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="a < 60 s soak (shows the method, not a leak rate)")
    ap.add_argument("--minutes", type=float, default=60.0, help="soak length (default 60)")
    ap.add_argument("--scenario", default="demo")
    ap.add_argument("--rig", default=None)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--render-seconds", type=float, default=20.0, help="pre-rendered loop length (looped)")
    ap.add_argument("--restarts", type=int, default=2, help="short daemon runs after the soak (leak per start)")
    a = ap.parse_args(argv)
    logging.basicConfig(level=logging.WARNING, format="%(levelname)s %(name)s: %(message)s")
    total_s = 30.0 if a.quick else a.minutes * 60.0
    warmup_s = 10.0 if a.quick else min(120.0, total_s / 4)
    period_s = 1.0 if a.quick else 5.0
    rig = e2e.load_bench_rig(a.rig)
    session = e2e.pre_rendered(a.scenario, rig=rig, seed=a.seed, seconds=a.render_seconds)
    print(f"soak: {total_s / 60:.1f} min ({warmup_s:.0f} s warm-up) on {a.scenario} looped every "
          f"{a.render_seconds:.0f} s; load average {e2e.load_average()}; {os.cpu_count()} cores")
    rows: list[tuple[float, int, int, int, int]] = [(0.0, rss_kib(), fd_count(), thread_count(), rss_kib("VmRSS"))]

    def sample(elapsed_s: float) -> None:
        rows.append((elapsed_s, rss_kib(), fd_count(), thread_count(), rss_kib("VmRSS")))
    # records=False: the bench's per-FrameSet latency records (~1.3 kB each) would be the growth
    r = e2e.run_daemon(session, rig_path=a.rig, seconds=total_s - warmup_s, warmup_s=warmup_s,
                       sample=sample, sample_period_s=period_s, records=False)
    after = (rss_kib(), fd_count(), thread_count())
    s = np.asarray(rows, float)
    g = growth(s, warmup_s)
    pre = s[s[:, 0] < warmup_s]
    warm_growth = (pre[-1, 1] - pre[0, 1]) / pre[0, 1] if len(pre) > 1 else float("nan")
    print(f"samples: {len(s)}; sustained {r.fps:.2f} framesets/s, dropped {100 * r.dropped_share:.2f} %, "
          f"latency p95 {r.latency_ms['p95']:.1f} ms; load average {e2e.load_average()}")
    post = s[s[:, 0] >= warmup_s]
    print(f"VmRSS (incl. mapped files) {post[0, 4] / 1024:.0f} -> {post[-1, 4] / 1024:.0f} MiB after warm-up")
    print(f"RssAnon {g['rss_start_mib']:.0f} -> {g['rss_end_mib']:.0f} MiB after warm-up "
          f"({100 * g['rss_growth_share']:+.2f} %, slope {g['rss_slope_mib_per_h']:+.1f} MiB/h, max "
          f"{g['rss_max_mib']:.0f} MiB); fds {g['fd_growth']:+d}; threads {g['thread_growth']:+d}")
    print(f"baseline (warm-up itself: start-up allocation): RSS {100 * warm_growth:+.1f} %; ratio steady/warm-up "
          f"{g['rss_growth_share'] / warm_growth if warm_growth else float('nan'):.3f}")
    print(f"after the daemon stopped: RSS {after[0] / 1024:.0f} MiB, fds {after[1]} "
          f"(start {rows[0][2]}), threads {after[2]} (start {rows[0][3]})")
    per_start = restarts(session, rig_path=a.rig, n=a.restarts, first=after)
    print(json.dumps({"rss_growth_share": round(g["rss_growth_share"], 5), "fd_growth": g["fd_growth"],
                      "thread_growth": g["thread_growth"]}))
    return 0


if __name__ == "__main__":
    sys.exit(main())
