"""Occlusion test: blocked-numpy reference vs the fast depth-buffer version (issue 5 item 3).

Clouds: a table top and boxes (occluders) seen from the child's eye, the visible set S taken at
1k, 5k, 20k and 200k points, snapped to voxel centres as the map stores them (4 mm, finer when
needed for N); ``--raw`` uses the raw random points instead. The reference is O(N^2); its rows (one per tested point) are
independent, so beyond ``--ref-full`` points it is run on a random subset of rows against the
whole S and its time scaled by N / rows (said in the output). Agreement is on those rows, at
200k too (rows only, not timed). ``path`` says which method ``occluded_fast`` took: the exact
candidate-pair version (few pairs) or the envelope buffer (occlusion_buffer.py: per-point passes
in 16k-point chunks, a uint16 chamfer pyramid, workspace arrays reused between calls; the per-point
passes in C when the kernels are built, with an exact apex check). At 200k the same cloud is also
run without the C kernels and without the apex check (the baselines, in this process). Times are
this thread's CPU (OpenCV on one thread), best of the repeats, with the wall time and the load
average beside them; ``first`` is the first call at that N (it grows the workspace: page faults).
Goal: 200k points <= 5 ms; >= 100x the reference at 20k; agreement >= 99%.
"""

from __future__ import annotations

import os

os.environ["DEPTHAI_PROTOCOL"] = "usb"
os.environ["DEPTHAI_TELEMETRY"] = "0"

import argparse  # noqa: E402
import json  # noqa: E402
import time  # noqa: E402

import cv2  # noqa: E402
import numpy as np  # noqa: E402

from gazetable.service.attention import envelope, occlusion_buffer  # noqa: E402
from gazetable.service.attention.visibility import (exact_max_pairs_limit, occluded_exact,  # noqa: E402
                                                    occluded_fast, occluded_reference, visible_mask)

EYE = np.array([-650.0, 0.0, 300.0])
D = np.array([900.0, 0.0, -300.0]) / np.linalg.norm([900.0, 0.0, -300.0])


def cloud(rng: np.random.Generator, n_visible: int, *, voxel_mm: float = 0.0) -> np.ndarray:
    """Dense table + 8 boxes; returns exactly ``n_visible`` points of the visible set S.

    ``voxel_mm`` > 0 snaps the cloud to voxel centres first, as the map stores it (the voxel
    size shrinks with N so the cloud stays that large)."""
    pts: list[np.ndarray] = []
    total = 0
    boxes = [(np.r_[rng.uniform(-300, 500), rng.uniform(-250, 250), 0.0], rng.uniform(40, 140, 3)) for _ in range(8)]
    while total < n_visible:
        k = max(4 * n_visible, 4000)
        table = np.c_[rng.uniform(-600, 600, k), rng.uniform(-400, 400, k), np.zeros(k)]
        parts = [table]
        for c, s in boxes:
            m = k // 8
            p = rng.uniform(-0.5, 0.5, (m, 3)) * s
            f = rng.integers(0, 3, m)
            p[np.arange(m), f] = np.sign(p[np.arange(m), f]) * s[f] / 2
            parts.append(p + c + [0, 0, s[2] / 2])
        allp = np.concatenate(parts)
        if voxel_mm > 0:
            allp = np.unique(np.round(allp / voxel_mm), axis=0) * voxel_mm
        S = allp[visible_mask(allp, EYE, D, epsilon_deg=15)]
        pts.append(S)
        total += S.shape[0]
        if voxel_mm > 0 and total < n_visible:  # too coarse for this many points: start finer
            voxel_mm *= 0.8
            pts, total = [], 0
    S = np.unique(np.concatenate(pts), axis=0) if voxel_mm > 0 else np.concatenate(pts)
    return S[rng.choice(S.shape[0], n_visible, replace=False)]


def time_best(fn, repeats: int) -> tuple[float, object]:
    """Best-of CPU time of this thread (the machine is shared: wall time counts others' load).

    OpenCV is set to one thread in main(), so this thread's CPU time is all the work."""
    best, out = float("inf"), None
    for _ in range(repeats):
        t = time.thread_time()
        out = fn()
        best = min(best, time.thread_time() - t)
    return best, out


def time_wall(fn, repeats: int) -> float:
    best = float("inf")
    for _ in range(repeats):
        t = time.perf_counter()
        fn()
        best = min(best, time.perf_counter() - t)
    return best


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="fewer reference rows and repeats (< 60 s)")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--theta-deg", type=float, default=5.0)
    ap.add_argument("--raw", action="store_true", help="raw random clouds instead of voxel-map clouds")
    a = ap.parse_args()
    cv2.setNumThreads(1)  # thread CPU time then counts all of the fast version's work
    rng = np.random.default_rng(a.seed)
    ref_full = 5000 if a.quick else 20000
    rows = 1000 if a.quick else 4000
    rows_200k = 300 if a.quick else 1000
    out: dict[str, float] = {}
    agreements = []
    for n in (1000, 5000, 20000, 200000):
        S = cloud(rng, n, voxel_mm=0.0 if a.raw else 4.0)
        t_first = time.thread_time()
        occluded_fast(S, EYE, D, theta_deg=a.theta_deg)
        t_first = time.thread_time() - t_first
        base: dict[str, tuple[float, np.ndarray]] = {}
        if n == 200000:  # with the baselines, interleaved: this machine's speed drifts by up to 2x within minutes
            runs = _interleaved(S, a.theta_deg, 9 if a.quick else 21)
            tf, fast = runs.pop("fast")
            base = runs
        else:
            tf, fast = time_best(lambda: occluded_fast(S, EYE, D, theta_deg=a.theta_deg), 3 if a.quick else 7)
        tw = time_wall(lambda: occluded_fast(S, EYE, D, theta_deg=a.theta_deg), 3 if a.quick else 7)
        exact = n <= 6000 and occluded_exact(S, EYE, D, theta_deg=a.theta_deg, max_pairs=exact_max_pairs_limit()) is not None
        line = (f"N={n:>6}: fast {tf * 1e3:8.2f} ms CPU ({tw * 1e3:.2f} wall, first {t_first * 1e3:.2f}, load "
                f"{os.getloadavg()[0]:.1f}, {'exact' if exact else 'buffer'})  hidden {np.mean(fast):.3f}")
        if n <= ref_full:
            tr, ref = time_best(lambda: occluded_reference(S, EYE, D, theta_deg=a.theta_deg), 1)
            agree = float(np.mean(ref == fast))
            line += f"  reference {tr * 1e3:9.1f} ms (full)"
        elif n <= 20000:
            idx = rng.choice(n, rows, replace=False)
            # the reference's rows against the whole S: rows are independent, so time scales by n/rows
            t0 = time.thread_time()
            sub = _rows_reference(S, idx, a.theta_deg)
            tr = (time.thread_time() - t0) * n / rows
            agree = float(np.mean(sub == fast[idx]))
            line += f"  reference ~{tr * 1e3:9.1f} ms (from {rows} rows, scaled)"
        else:
            idx = rng.choice(n, rows_200k, replace=False)
            tr = float("nan")
            ref_rows = _rows_reference(S, idx, a.theta_deg)
            agree = float(np.mean(ref_rows == fast[idx]))
            line += f"  reference: {rows_200k} rows only (not timed, O(N^2))  agreement {agree:.4f}"
            for name, (tb, hid) in base.items():
                print(f"  baseline in this process, {name}: {tb * 1e3:.2f} ms CPU (ratio {tb / tf:.2f}x),"
                      f" agreement {np.mean(ref_rows == hid[idx]):.4f}")
        agreements.append(agree)
        if np.isfinite(tr):
            line += f"  speedup {tr / tf:7.1f}x  agreement {agree:.4f}"
        print(line)
        if n == 20000:
            out["speedup_20k"] = round(tr / tf, 1)
        if n == 200000:
            out["fast_ms_200k"] = round(tf * 1e3, 2)
    out["agreement"] = round(min(agreements), 4)
    print(f"goals: fast_ms_200k <= 5 ({out['fast_ms_200k']}), speedup_20k >= 100 ({out['speedup_20k']}),"
          f" agreement >= 0.99 ({out['agreement']})")
    print(json.dumps({"fast_ms_200k": out["fast_ms_200k"], "speedup_20k": out["speedup_20k"],
                      "agreement": out["agreement"]}))


VARIANTS = {"fast": (True, True), "numpy passes": (False, False), "kernels, no apex check": (True, False)}


def _interleaved(S: np.ndarray, theta_deg: float, rounds: int) -> dict[str, tuple[float, np.ndarray]]:
    """Best CPU time and answer of each variant, timed in turns: the buffer as shipped ("fast"),
    without the C kernels (numpy passes, cv2.transform and cv2.remap: the code before 2026-12-20),
    and with the kernels but without the exact apex check."""
    best: dict[str, tuple[float, np.ndarray]] = {}
    native = envelope._kernels is not None
    try:
        for k, (nat, apex) in VARIANTS.items():  # grows each path's workspace arrays
            envelope.NATIVE, occlusion_buffer.APEX_CHECK = nat and native, apex
            occluded_fast(S, EYE, D, theta_deg=theta_deg)
        for _ in range(rounds):
            for k, (nat, apex) in VARIANTS.items():
                envelope.NATIVE, occlusion_buffer.APEX_CHECK = nat and native, apex
                t, hid = time_best(lambda: occluded_fast(S, EYE, D, theta_deg=theta_deg), 1)
                if t < best.get(k, (float("inf"), None))[0]:
                    best[k] = (t, hid)
    finally:
        envelope.NATIVE, occlusion_buffer.APEX_CHECK = native, True
    return best


def _rows_reference(S: np.ndarray, idx: np.ndarray, theta_deg: float) -> np.ndarray:
    """The reference definition for the rows ``idx`` of S against all of S (blocked)."""
    from gazetable.service.attention.visibility import sightline_coords
    c = sightline_coords(S, EYE, D).astype(np.float64)
    tan_t = np.tan(np.radians(theta_deg))
    out = np.zeros(idx.size, dtype=bool)
    blk = max(1, min(256, (1 << 22) // len(S)))  # (blk, N) float64 temporaries of <= 32 MB
    for i0 in range(0, idx.size, blk):
        q = c[idx[i0:i0 + blk]]
        da = q[:, None, 0] - c[None, :, 0]
        dw2 = (q[:, None, 1] - c[None, :, 1]) ** 2 + (q[:, None, 2] - c[None, :, 2]) ** 2
        out[i0:i0 + blk] = ((da > 0) & (dw2 < (tan_t * da) ** 2)).any(axis=1)
    return out


if __name__ == "__main__":
    main()
