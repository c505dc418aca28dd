"""Eye-centre accuracy on the twin: seed 002 Eq. (1) (integer-differential) vs MediaPipe's iris
landmarks, by the normalised error e = max(d_l, d_r) / d of seed 002 Eq. (4), beside its Table I.

    python bench/eye_centre.py [--quick] [--scenario gaze_eval,yaw_sweep] [--rig FILE] [--seed 0,1,2,3,4]

Scored on every frame where the twin shows both pupils in the image (no blink): the best view
(the camera closest to the face's true forward direction, the one gaze uses; the JSON line) and
every face camera (printed too). A camera that finds no face there counts as a miss (e = inf).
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

import numpy as np  # noqa: E402

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))
from bench import perception_twin as pt  # noqa: E402
from gazetable.core.rig import default_rig, load_rig  # noqa: E402
from gazetable.service.perception.face_stage import FaceStage  # noqa: E402
from gazetable.service.perception.selector import CameraSelector  # noqa: E402
from gazetable.service.stage import FrameContext  # noqa: E402

TABLE_I = {"Hamouz et al.": (59.0, 77.0, 93.0), "Timm et al.": (82.5, 93.4, 98.0), "Valenti et al.": (86.1, 91.7, 97.9),
           "Markus et al.": (89.9, 97.1, 99.7), "seed 002 (proposed)": (86.8, 96.6, 99.9)}
THRESHOLDS = (0.05, 0.10, 0.25)


def visible_pupils(truth: dict, camera_w: int, camera_h: int) -> np.ndarray | None:
    """(2, 2) true pupil pixels (left, right) when both are in the image and the eyes are open."""
    if not truth.get("present") or float(truth.get("blink") or 0.0) > 0.3:
        return None
    px = truth.get("camera", {}).get("pupil_px", {})
    pts = [px.get("left"), px.get("right")]
    if any(p is None for p in pts):
        return None
    a = np.asarray(pts, dtype=float)
    inside = (a[:, 0] >= 0) & (a[:, 0] < camera_w) & (a[:, 1] >= 0) & (a[:, 1] < camera_h)
    return a if inside.all() else None


def best_camera(rig, truth: dict) -> str | None:
    """The face camera whose direction from the head is closest to the head's true forward axis."""
    h = pt.common(truth).get("head")
    if not h:
        return None
    R, t = np.asarray(h["R"], dtype=float), np.asarray(h["t_mm"], dtype=float)
    def off(sid: str) -> float:
        d = rig.sensor(sid).T_table_sensor.t - t
        return float(np.degrees(np.arccos(np.clip(R[:, 0] @ d / np.linalg.norm(d), -1, 1))))
    return min(pt.FACE_CAMS, key=off)


def normalised_error(est: np.ndarray | None, true: np.ndarray) -> float:
    if est is None or not np.all(np.isfinite(est)):
        return float("inf")
    d = float(np.linalg.norm(true[0] - true[1]))
    return float(np.max(np.linalg.norm(est - true, axis=1)) / max(d, 1e-6))


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--quick", action="store_true", help="seed 0, low frame rate")
    ap.add_argument("--scenario", default="gaze_eval,yaw_sweep")
    ap.add_argument("--rig", default=None)
    ap.add_argument("--seed", default=None, help="comma-separated seeds (default 0-4; --quick: 0)")
    ap.add_argument("--fps", type=float, default=None, help="render rate (default 10; --quick 2 / 1)")
    args = ap.parse_args(argv)
    logging.basicConfig(level=logging.WARNING, format="%(levelname)s %(name)s: %(message)s")
    rig = load_rig(args.rig) if args.rig else default_rig()
    seeds = [int(s) for s in args.seed.split(",")] if args.seed else ([0] if args.quick else [0, 1, 2, 3, 4])
    names = [s.strip() for s in args.scenario.split(",") if s.strip()]
    e_int, e_iris, per_yaw, best_i, best_b = [], [], {}, [], []
    t_eq1 = 0.0
    for seed in seeds:
        for i, name in enumerate(names):
            fps = args.fps or ((2.0 if i == 0 else 1.0) if args.quick else 10.0)
            sess = pt.ensure_session(name, rig=rig, seed=seed, fps=fps, seconds=None)
            # check_period=1: every camera runs on every frame (each is scored).
            face = FaceStage(rig, CameraSelector(pt.FACE_CAMS, check_period=1), eye_method="intdiff")
            try:
                for fs, truth in pt.framesets(sess):
                    ctx = FrameContext(fs, rig)
                    t0 = time.process_time()
                    face.process(fs, ctx)
                    t_eq1 += time.process_time() - t0
                    face.selector.reset()
                    yaw = pt.head_yaw_deg(truth)
                    best = best_camera(rig, truth)
                    for sid in pt.FACE_CAMS:
                        cam = rig.sensor(sid).camera
                        true = visible_pupils(truth.get(sid) or {}, cam.width, cam.height)
                        if true is None:
                            continue
                        obs = ctx.faces.get(sid)
                        a = normalised_error(obs.eye_centres_px if obs else None, true)
                        b = normalised_error(obs.iris_centres_px if obs else None, true)
                        e_int.append(a)
                        e_iris.append(b)
                        if sid == best:
                            best_i.append(a)
                            best_b.append(b)
                        if yaw is not None:
                            per_yaw.setdefault(int(15 * round(abs(yaw) / 15)), []).append((a, b))
            finally:
                face.close()
    ei, eb = np.array(best_i), np.array(best_b)
    ai, ab = np.array(e_int), np.array(e_iris)
    share = lambda e, t: 100.0 * float(np.mean(e <= t)) if e.size else float("nan")  # noqa: E731
    print(f"seeds {seeds}, scenarios {names}: {ei.size} frames (best view), {ai.size} eye pairs (all cameras)")
    print("method                          e<=0.05  e<=0.10  e<=0.25")
    for label, x, y in (("best view", ei, eb), ("all cameras", ai, ab)):
        print(f"{'Eq. (1) integer-diff., ' + label:31s} {share(x, .05):7.1f}% {share(x, .10):7.1f}% {share(x, .25):7.1f}%")
        print(f"{'MediaPipe iris, ' + label:31s} {share(y, .05):7.1f}% {share(y, .10):7.1f}% {share(y, .25):7.1f}%")
    print("seed 002 Table I (BioID, frontal photos, for reference):")
    for k, (a, b, c) in TABLE_I.items():
        print(f"  {k:29s} {a:7.1f}% {b:7.1f}% {c:7.1f}%")
    if ei.size:
        fin = np.isfinite(ei) & np.isfinite(eb)
        print(f"best view: median e Eq. (1) {np.median(ei[fin]):.4f} vs iris {np.median(eb[fin]):.4f} "
              f"(ratio {np.median(ei[fin]) / np.median(eb[fin]):.2f}); share e<=0.05 ratio "
              f"{share(ei, .05) / max(share(eb, .05), 1e-9):.2f}")
    for y in sorted(per_yaw):
        a = np.array(per_yaw[y])
        print(f"  all cameras, head yaw {y:3d}: n={len(a):4d} e<=0.05 Eq.(1) {share(a[:, 0], .05):5.1f}%  "
              f"iris {share(a[:, 1], .05):5.1f}%")
    print(f"face stage incl. Eq. (1) CPU: {t_eq1:.1f} s")
    r = lambda x: None if not np.isfinite(x) else round(float(x), 2)  # noqa: E731
    print(json.dumps({"intdiff_e005": r(share(ei, .05)), "intdiff_e010": r(share(ei, .10)),
                      "intdiff_e025": r(share(ei, .25)), "iris_e005": r(share(eb, .05)),
                      "iris_e010": r(share(eb, .10)), "iris_e025": r(share(eb, .25))}))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
