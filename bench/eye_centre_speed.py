"""CPU time per eye of the Eq. (1) response search: one FFT against cached kernel spectra (now) vs
the former ~120 small filter2D tiles per eye (``_responses_reference``), on real twin eye patches.

    python bench/eye_centre_speed.py [--quick] [--scenario gaze_eval,yaw_sweep] [--rig FILE] [--seed 0]

Eye patches are cut from the face-camera frames of pre-rendered twin sessions with the true eye
corners, warped exactly as ``localise_eye_centre`` warps them. Both implementations run on every
patch in the same process, interleaved (so both see the same machine load); the results must agree
(same argmax r, x, y; D within 1e-6 relative), which is printed too. Times are CPU (thread_time)
beside wall time, with the load average. Last line: JSON {ms_per_eye_new, ms_per_eye_old, speedup}.
"""

from __future__ import annotations

import os

os.environ["DEPTHAI_PROTOCOL"] = "usb"
os.environ["DEPTHAI_TELEMETRY"] = "0"

import argparse  # noqa: E402
import json  # noqa: E402
import logging  # noqa: E402
import sys  # noqa: E402
import time  # noqa: E402
from pathlib import Path  # noqa: E402

import cv2  # noqa: E402
import numpy as np  # noqa: E402

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))
from bench import perception_twin as pt  # noqa: E402
from gazetable.core.rig import default_rig, load_rig  # noqa: E402
from gazetable.service.perception import eye_centre as ec  # noqa: E402

logger = logging.getLogger(__name__)


def eye_patch(gray: np.ndarray, nasal_px: np.ndarray, temporal_px: np.ndarray) -> np.ndarray | None:
    """The normalised grey eye patch ``localise_eye_centre`` searches (same warp and blur)."""
    axis = temporal_px - nasal_px
    L = float(np.hypot(*axis))
    if L < 4.0:
        return None
    pw, ph = int(round(1.3 * ec.PATCH_EYE_WIDTH_PX)), int(round(0.8 * ec.PATCH_EYE_WIDTH_PX))
    ang = np.degrees(np.arctan2(axis[1], axis[0])) - (180.0 if axis[0] < 0 else 0.0)
    c = 0.5 * (nasal_px + temporal_px)
    M = cv2.getRotationMatrix2D((float(c[0]), float(c[1])), float(ang), ec.PATCH_EYE_WIDTH_PX / L)
    M[:, 2] += np.array([pw / 2.0, ph / 2.0]) - c
    patch = cv2.warpAffine(gray, M, (pw, ph), flags=cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)
    return cv2.GaussianBlur(patch, (3, 3), 0)


def collect_eyes(sessions: list[Path], *, max_framesets: int
                 ) -> list[tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]]:
    """(grey frame, nasal, temporal, patch) for every open, visible eye of every face camera."""
    out = []
    for sess in sessions:
        for k, (fs, truth) in enumerate(pt.framesets(sess)):
            if k >= max_framesets:
                break
            for sid in pt.FACE_CAMS:
                t = truth.get(sid) or {}
                corners = (t.get("camera") or {}).get("eye_corners_px") or {}
                if sid not in fs.frames or float(t.get("blink") or 0.0) > 0.3:
                    continue
                gray = cv2.cvtColor(fs.frames[sid].image, cv2.COLOR_BGR2GRAY)
                for eye in ("left", "right"):
                    if corners.get(eye) is None:
                        continue
                    n, tm = np.asarray(corners[eye], dtype=np.float64)
                    h, w = gray.shape
                    if not all(0 <= p[0] < w and 0 <= p[1] < h for p in (n, tm)):
                        continue
                    patch = eye_patch(gray, n, tm)
                    if patch is not None:
                        out.append((gray, n, tm, patch))
    return out


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--quick", action="store_true", help="seed 0, 2 fps, first 20 framesets per scenario")
    ap.add_argument("--scenario", default="gaze_eval,yaw_sweep")
    ap.add_argument("--rig", default=None)
    ap.add_argument("--seed", default="0", help="comma-separated seeds")
    ap.add_argument("--repeats", type=int, default=None, help="timed passes over all patches (default 3; --quick 2)")
    args = ap.parse_args(argv)
    logging.basicConfig(level=logging.WARNING, format="%(levelname)s %(name)s: %(message)s")
    rig = load_rig(args.rig) if args.rig else default_rig()
    seeds = [int(s) for s in args.seed.split(",")]
    names = [s.strip() for s in args.scenario.split(",") if s.strip()]
    sessions = [pt.ensure_session(n, rig=rig, seed=s, fps=2.0, seconds=None) for s in seeds for n in names]
    eyes = collect_eyes(sessions, max_framesets=20 if args.quick else 10**9)
    if not eyes:
        print("no visible eyes in these sessions")
        print(json.dumps({"ms_per_eye_new": None, "ms_per_eye_old": None, "speedup": None}))
        return 1
    repeats = args.repeats or (2 if args.quick else 3)
    # localise_eye_centre's radius range at its default iris_to_width (0.14, 0.30).
    r_lo = max(2, int(np.floor(0.14 * ec.PATCH_EYE_WIDTH_PX)))
    radii = np.arange(r_lo, max(r_lo, int(np.ceil(0.30 * ec.PATCH_EYE_WIDTH_PX))) + 1)
    cw = ec.DEFAULT_CENTRE_WEIGHT

    # Agreement first (also warms the kernel caches of both).
    same_argmax, worst_rel = 0, 0.0
    for _, _, _, p in eyes:
        new, ref = ec._stack_responses(p, radii, cw), ec._responses_reference(p, radii, cw)
        same_argmax += int(np.argmax(new) == np.argmax(ref))
        nz = ref != 0
        worst_rel = max(worst_rel, float(np.max(np.abs(new[nz].astype(np.float64) - ref[nz]) / ref[nz])))

    cpu = {"new": 0.0, "old": 0.0, "full": 0.0}
    wall = dict.fromkeys(cpu, 0.0)
    fns = {"new": lambda p: ec._stack_responses(p, radii, cw), "old": lambda p: ec._responses_reference(p, radii, cw)}
    load0 = os.getloadavg()[0]
    for _ in range(repeats):
        for gray, n, tm, p in eyes:  # interleaved, so both see the same load
            for key, fn in fns.items():
                c0, w0 = time.thread_time(), time.perf_counter()
                fn(p)
                cpu[key] += time.thread_time() - c0
                wall[key] += time.perf_counter() - w0
            c0, w0 = time.thread_time(), time.perf_counter()
            ec.localise_eye_centre(gray, n, tm)  # the whole per-eye call: warp, blur, responses, argmax
            cpu["full"] += time.thread_time() - c0
            wall["full"] += time.perf_counter() - w0
    load1 = os.getloadavg()[0]
    runs = repeats * len(eyes)
    ms = {k: 1e3 * v / runs for k, v in cpu.items()}
    ms_wall = {k: 1e3 * v / runs for k, v in wall.items()}
    print(f"sessions {[s.name for s in sessions]}: {len(eyes)} eye patches {eyes[0][3].shape}, radii "
          f"{int(radii[0])}-{int(radii[-1])}, {repeats} passes; load average {load0:.1f} -> {load1:.1f}")
    print(f"agreement: same argmax (r, y, x) on {same_argmax}/{len(eyes)}, max relative D difference {worst_rel:.2e}")
    print(f"responses per eye, FFT (now):        {ms['new']:.3f} ms CPU  ({ms_wall['new']:.3f} ms wall)")
    print(f"responses per eye, filter2D (before): {ms['old']:.3f} ms CPU  ({ms_wall['old']:.3f} ms wall)")
    print(f"ratio before/now: {ms['old'] / ms['new']:.1f}x CPU, {ms_wall['old'] / ms_wall['new']:.1f}x wall")
    print(f"whole localise_eye_centre per eye (now): {ms['full']:.3f} ms CPU ({ms_wall['full']:.3f} ms wall)")
    print(json.dumps({"ms_per_eye_new": round(ms["new"], 3), "ms_per_eye_old": round(ms["old"], 3),
                      "speedup": round(ms["old"] / ms["new"], 2)}))
    return 0 if same_argmax == len(eyes) and worst_rel <= 1e-6 else 1


if __name__ == "__main__":
    raise SystemExit(main())
