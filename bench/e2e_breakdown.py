"""Where the end-to-end latency goes: per FrameSet segments from the context's monotonic stamps.

The daemon stamps each FrameContext (``ctx.stamps_ns``, ``time.monotonic_ns()``): the
synchronizer when the FrameSet's last frame arrived (``complete``) and when the perception
thread took it (``taken``), the perception thread when its stages finished (``perceived``), the
analysis thread when it took the context (``analysis``), and the pipeline after every stage (by
stage name). With the capture time of the selected face frame and the subscriber's arrival stamp
(one clock for every process on a Linux host) the latency splits into consecutive segments
that add up to the whole.
"""

from __future__ import annotations

import logging
from collections.abc import Mapping, Sequence
from typing import Any

import numpy as np

logger = logging.getLogger(__name__)

SEGMENTS = ("sync_wait", "perception_queue", "perception", "handoff_wait", "analysis", "bus_to_subscriber")


def segments_ms(stamps_ns: Mapping[str, int], *, capture_ns: int, recv_ns: int, before_bus: str) -> dict[str, float] | None:
    """One FrameSet's segments (ms), or None when a stamp is missing (e.g. a stage thread's first set)."""
    need = ("complete", "taken", "perceived", "analysis", before_bus)
    if any(k not in stamps_ns for k in need):
        return None
    marks = [capture_ns, *(stamps_ns[k] for k in need), recv_ns]
    return {name: (b - a) / 1e6 for name, a, b in zip(SEGMENTS, marks[:-1], marks[1:])}


def breakdown(rows: Sequence[tuple[int, int]], stamps: Mapping[int, Mapping[str, int]], capture: Mapping[int, int], *,
              stage_names: Sequence[str], window_ns: tuple[int, int]) -> dict[str, dict[str, float]]:
    """p50/p95/max (ms) of every segment over the received messages whose capture lies in ``window_ns``.

    ``rows`` are the subscriber's (t_ref_ns, recv_ns); ``stamps`` and ``capture`` are keyed by t_ref_ns.
    """
    names = list(stage_names)
    before_bus = names[names.index("bus") - 1] if "bus" in names and names.index("bus") > 0 else names[-1]
    t0, t1 = window_ns
    per: dict[str, list[float]] = {k: [] for k in SEGMENTS}
    for t_ref, recv in rows:
        cap = capture.get(t_ref)
        st = stamps.get(t_ref)
        if cap is None or st is None or not t0 <= cap <= t1:
            continue
        seg = segments_ms(st, capture_ns=cap, recv_ns=recv, before_bus=before_bus)
        if seg is not None:
            for k, v in seg.items():
                per[k].append(v)
    # the analysis thread's stages one by one (stamped after each): which one makes its tail
    stage_keys = [n for n in names if n not in ("face", "selector", "bus")]
    for t_ref, recv in rows:
        cap, st = capture.get(t_ref), stamps.get(t_ref)
        if cap is None or st is None or not t0 <= cap <= t1 or "analysis" not in st:
            continue
        prev = st["analysis"]
        for n in stage_keys:
            if n in st:
                per.setdefault(f"  {n}", []).append((st[n] - prev) / 1e6)
                prev = st[n]
    out = {}
    for k, vals in per.items():
        a = np.asarray(vals, float)
        out[k] = {"n": int(a.size), "p50": float(np.percentile(a, 50)) if a.size else float("nan"),
                  "p95": float(np.percentile(a, 95)) if a.size else float("nan"),
                  "max": float(a.max()) if a.size else float("nan")}
    return out


def report(label: str, parts: Mapping[str, Mapping[str, float]]) -> None:
    print(f"[{label}] latency breakdown (ms, p50 / p95 / max):")
    for k, v in parts.items():
        print(f"[{label}]   {k:<18} {v['p50']:7.1f} / {v['p95']:7.1f} / {v['max']:7.1f}  (n={v['n']})")


def report_run(label: str, r: Any) -> None:
    """Print one run of bench/end_to_end.py (its RunResult): rate, latency, CPU, stages, breakdown."""
    print(f"[{label}] {r.seconds:.1f} s measured: {r.fps:.2f} framesets/s ({r.processed} processed, "
          f"{r.complete} complete of {r.expected} expected), dropped {100 * r.dropped_share:.2f} %")
    print(f"[{label}] latency face frame capture->subscriber (n={r.received}): p50 {r.latency_ms['p50']:.1f} ms, "
          f"p95 {r.latency_ms['p95']:.1f} ms, p99 {r.latency_ms['p99']:.1f} ms, max {r.latency_ms['max']:.1f} ms")
    e = r.latency_earliest_ms
    if e:
        print(f"[{label}] latency earliest frame of the FrameSet->subscriber: p50 {e['p50']:.1f} ms, "
              f"p95 {e['p95']:.1f} ms, p99 {e['p99']:.1f} ms, max {e['max']:.1f} ms")
    print(f"[{label}] process CPU {100 * r.process_cpu_share:.0f} % of one core (what the load left us); "
          f"CPU demand at 30 fps {r.cores_needed:.2f} cores; synchronizer {r.sync}")
    print(f"[{label}] CPU by thread (share of one core): "
          + ", ".join(f"{k} {100 * v:.0f} %" for k, v in r.thread_cpu_share.items() if v >= 0.005))
    for name, st in r.stages.items():
        print(f"[{label}]   stage {name:<10} {st['cpu_ms_mean']:7.2f} ms CPU, {st['wall_ms_mean']:7.2f} ms wall "
              f"per frameset ({100 * st['cpu_share']:5.1f} % core), errors {st['errors']}")
    if r.breakdown:
        report(label, r.breakdown)
    if r.gc:
        print(f"[{label}] GC pauses in the measured window: "
              + ", ".join(f"{g} {v['n']}x p50 {v['p50_ms']:.1f} / max {v['max_ms']:.1f} ms" for g, v in r.gc.items()))
    if r.map_age_ms:
        print(f"[{label}] objects/map snapshot age at attention: p50 {r.map_age_ms['p50']:.0f} ms, "
              f"p95 {r.map_age_ms['p95']:.0f} ms")
