"""Gaze accuracy on the twin: 3D angle to the true visual axis per head yaw, before and after the
9-point calibration, beside seed 002 Table II.

    python bench/gaze_accuracy.py [--quick] [--scenario gaze_eval,yaw_sweep] [--rig FILE] [--seed 0,1,2,3,4]
                                  [--identity grace_hopper] [--reliefs 1.0,1.3,1.6]

Calibration uses 9 of the gaze_eval fixations (every third target), evaluation the others and
the whole yaw_sweep, so calibration and evaluation targets are disjoint (gaze_eval's targets are
>= 6.5 deg apart). The baseline in the same run is the uncalibrated anatomical model. Rows are
binned by the head's yaw from the table's forward axis (Table II's) and by camera-relative yaw
(the head's forward axis against the optical axis of the camera the selector used). Beside the
tuning face (astronaut) the held-out face (``--identity``, never used for tuning) and the head at
the other depth reliefs (``--reliefs``; drivers/twin/head.py DEPTH_GAIN), each calibrated on its
own gaze_eval; ``--quick`` runs the held-out face only, not the reliefs.
"""

from __future__ import annotations

import os

os.environ["DEPTHAI_PROTOCOL"] = "usb"
os.environ["DEPTHAI_TELEMETRY"] = "0"

import argparse  # noqa: E402
import json  # noqa: E402
import logging  # noqa: E402
import sys  # noqa: E402
from pathlib import Path  # noqa: E402

import numpy as np  # noqa: E402

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))
from bench import perception_twin as pt  # noqa: E402
from gazetable.calibration.gaze_model import (DEFAULT_PARAMS, GazeModelParams, angles_from_head_direction,  # noqa: E402
                                              fit_gaze_model)
from gazetable.core.geometry import angle_between_deg  # noqa: E402
from gazetable.core.rig import default_rig, load_rig  # noqa: E402
from gazetable.drivers.twin.head import DEPTH_GAIN, HELD_OUT_IDENTITY  # noqa: E402
from gazetable.service.perception import build_perception_stages  # noqa: E402
from gazetable.service.perception.features import calibration_samples  # noqa: E402
from gazetable.service.stage import FrameContext  # noqa: E402

logger = logging.getLogger("bench.gaze_accuracy")
YAWS = (0, 15, 30, 45)
TABLE_II = {0: (4.21, 5.90), 15: (5.49, 8.72), 30: (8.28, 13.48)}
RELIEFS = (1.0, DEPTH_GAIN, 1.6)


def run_pass(rig, session: Path, params: GazeModelParams, *, fps: float, collect_fix: set[int] | None = None,
             head_pose_method: str = "mediapipe") -> dict:
    """Perception over one session; per-frame errors (or calibration samples for ``collect_fix``)."""
    stages = build_perception_stages(rig, params=params, head_pose_method=head_pose_method)  # type: ignore[arg-type]
    rows, truths, samples = [], [], []
    try:
        for fs, truth in pt.framesets(session):
            ctx = FrameContext(fs, rig)
            for st in stages:
                st.process(fs, ctx)
            truths.append(truth)
            gt = pt.gaze_truth(truth)
            yaw = pt.head_yaw_deg(truth)
            g = ctx.gaze
            sel = ctx.selected_sensor
            row = {"face": g is not None and g.source == "face", "present": gt is not None, "yaw": yaw,
                   "err": np.nan, "h": np.nan, "v": np.nan,
                   "cam_yaw": pt.camera_yaw_deg(truth, rig.sensor(sel).T_table_sensor) if sel else None}
            if gt is not None and row["face"]:
                d = np.array(g.direction)
                row["err"] = float(angle_between_deg(d, gt[1]))
                R = np.asarray(pt.common(truth)["head"]["R"], dtype=float)
                te, de = angles_from_head_direction(R.T @ d)
                tt, dt = angles_from_head_direction(R.T @ gt[1])
                row["h"], row["v"] = float(abs(te - tt)), float(abs(de - dt))
            rows.append(row)
            if collect_fix is not None and row["face"] and gt is not None:
                samples.append((len(rows) - 1, ctx, truth))
    finally:
        for st in stages:
            st.close()
    fix = pt.fixation_ids(truths, fps=fps)
    out = {"rows": rows, "fix": fix, "samples": []}
    if collect_fix is not None:
        for i, ctx, truth in samples:
            if fix[i] not in collect_fix:
                continue
            obs = ctx.faces[ctx.selected_sensor]
            target = np.asarray(pt.common(truth)["gaze"]["fixation_point_mm"], dtype=float)
            spec = rig.sensor(obs.sensor_id)
            out["samples"] += calibration_samples(obs, spec.T_table_sensor, np.array(ctx.gaze.origin_mm), target,
                                                  camera=spec.camera if stages[2].frontalise else None,
                                                  mesh_mm=stages[2].mesh_mm)
    return out


def summarise(passes: list[dict]) -> dict:
    """Per-yaw per-frame and per-fixation errors over all passes (fixation ids made unique)."""
    frames: dict[int, list[float]] = {y: [] for y in YAWS}
    cam: dict[str, list[float]] = {f"{lo}-{hi}": [] for lo, hi in pt.CAMERA_YAW_BINS_DEG}
    hv: dict[int, list[tuple[float, float]]] = {y: [] for y in YAWS}
    fixes: dict[int, list[float]] = {y: [] for y in YAWS}
    n_face = n_all = 0
    for p in passes:
        rows, fix = p["rows"], p["fix"]
        for r in rows:
            if r["present"]:
                n_all += 1
                n_face += int(r["face"])
        per_fix: dict[int, list[tuple[float, float]]] = {}
        for r, f in zip(rows, fix):
            if r["yaw"] is None or not np.isfinite(r["err"]):
                continue
            if r["cam_yaw"] is not None:
                cam.setdefault(pt.camera_yaw_bin(r["cam_yaw"]), []).append(r["err"])
            y = int(15 * round(abs(r["yaw"]) / 15.0))
            if y in frames:
                frames[y].append(r["err"])
                hv[y].append((r["h"], r["v"]))
            if f >= 0:
                per_fix.setdefault(int(f), []).append((y, r["err"]))
        for vals in per_fix.values():
            y = vals[0][0]
            if y in fixes:
                fixes[y].append(float(np.median([e for _, e in vals])))
    mean = lambda xs: float(np.mean(xs)) if xs else float("nan")  # noqa: E731
    return {"frame": {y: mean(frames[y]) for y in YAWS}, "fix": {y: mean(fixes[y]) for y in YAWS},
            "n_fix": {y: len(fixes[y]) for y in YAWS},
            "h": {y: mean([a for a, _ in hv[y]]) for y in YAWS}, "v": {y: mean([b for _, b in hv[y]]) for y in YAWS},
            "frame_0_30": mean(sum((frames[y] for y in (0, 15, 30)), [])),
            "fix_0_30": mean(sum((fixes[y] for y in (0, 15, 30)), [])),
            "coverage": n_face / max(n_all, 1), "cam": {b: (mean(v), len(v)) for b, v in cam.items() if v}}


def evaluate(rig, seeds: list[int], *, fps: float, yaw_fps: float, cal_name: str, yaw_names: list[str],
             head_pose: str, identity: str | None = None, depth_gain: float | None = None) -> tuple[dict, dict, list]:
    """Uncalibrated and calibrated summaries (and fit residuals) of one face at one relief."""
    base_passes, cal_passes, residuals = [], [], []
    kw = {"identity": identity, "depth_gain": depth_gain}
    for seed in seeds:
        cal_sess = pt.ensure_session(cal_name, rig=rig, seed=seed, fps=fps, seconds=None, **kw)
        yaw_sess = [pt.ensure_session(n, rig=rig, seed=seed, fps=yaw_fps, seconds=None, **kw) for n in yaw_names]
        first = run_pass(rig, cal_sess, DEFAULT_PARAMS, fps=fps, collect_fix=set(range(0, 1000, 3)),
                         head_pose_method=head_pose)
        params, residual = fit_gaze_model(first["samples"])
        residuals.append(residual)
        print(f"{identity or 'astronaut'} relief {depth_gain or 1.3:g} seed {seed}: 9-point fit on {len(first['samples'])} "
              f"samples: a0={params.a0:.3f} a1={params.a1:.4f} b0={params.b0:.3f} b1={params.b1:.4f} residual "
              f"{residual:.2f} deg")
        cal_eval = run_pass(rig, cal_sess, params, fps=fps, head_pose_method=head_pose)
        # Evaluation excludes the calibration fixations of gaze_eval.
        for p in (first, cal_eval):
            p["rows"] = [dict(r, err=np.nan) if f >= 0 and f % 3 == 0 else r for r, f in zip(p["rows"], p["fix"])]
            p["fix"] = np.where((p["fix"] >= 0) & (p["fix"] % 3 == 0), -1, p["fix"])
        base_passes.append(first)
        cal_passes.append(cal_eval)
        for sess in yaw_sess:
            base_passes.append(run_pass(rig, sess, DEFAULT_PARAMS, fps=yaw_fps, head_pose_method=head_pose))
            cal_passes.append(run_pass(rig, sess, params, fps=yaw_fps, head_pose_method=head_pose))
    return summarise(base_passes), summarise(cal_passes), residuals


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--quick", action="store_true", help="seed 0, low frame rate, no reliefs (< 60 s once rendered)")
    ap.add_argument("--scenario", default="gaze_eval,yaw_sweep", help="calibration/eval scenario, then yaw scenario")
    ap.add_argument("--rig", default=None, help="rig file (default: the embedded default rig)")
    ap.add_argument("--seed", default=None, help="comma-separated seeds (default 0-4; --quick: 0)")
    ap.add_argument("--fps", type=float, default=None, help="render rate (default 10; --quick 2)")
    ap.add_argument("--head-pose", default="mediapipe", choices=("pnp", "mediapipe"))
    ap.add_argument("--identity", default=HELD_OUT_IDENTITY, help="the held-out face, reported beside the tuning one")
    ap.add_argument("--reliefs", default=",".join(f"{g:g}" for g in RELIEFS), help="depth reliefs of the head")
    args = ap.parse_args(argv)
    logging.basicConfig(level=logging.WARNING, format="%(levelname)s %(name)s: %(message)s")
    rig = load_rig(args.rig) if args.rig else default_rig()
    seeds = [int(s) for s in args.seed.split(",")] if args.seed else ([0] if args.quick else [0, 1, 2, 3, 4])
    fps = args.fps or (2.0 if args.quick else 10.0)
    names = [s.strip() for s in args.scenario.split(",") if s.strip()]
    run = dict(fps=fps, yaw_fps=fps / 2 if args.quick else fps, cal_name=names[0], yaw_names=names[1:],
               head_pose=args.head_pose)
    base, cal, residuals = evaluate(rig, seeds, **run)
    print(f"\nseeds {seeds}, {fps:g} fps, head pose {args.head_pose}, tuning face; 3D error to the visual axis (deg)")
    print("yaw | uncal fix | cal fix (n) | cal frame | cal |h| |v| | seed 002 Table II h / v | cal/uncal")
    for y in YAWS:
        t2 = TABLE_II.get(y)
        t2s = f"{t2[0]:5.2f} / {t2[1]:5.2f}" if t2 else "    -  /   -  "
        ratio = cal["fix"][y] / base["fix"][y] if base["fix"][y] else float("nan")
        print(f"{y:3d} | {base['fix'][y]:9.2f} | {cal['fix'][y]:6.2f} ({cal['n_fix'][y]:3d}) | {cal['frame'][y]:9.2f} | "
              f"{cal['h'][y]:5.2f} {cal['v'][y]:5.2f} | {t2s}         | {ratio:5.2f}")
    print("camera-relative yaw (the selected camera): " + ", ".join(
        f"{b} deg {e:.2f} (n={n})" for b, (e, n) in cal["cam"].items()))
    print(f"calibrated per-fixation mean yaw 0-30: {cal['fix_0_30']:.2f} deg (goal <= 4.0; uncalibrated "
          f"{base['fix_0_30']:.2f}); coverage {cal['coverage']:.3f} (goal >= 0.95); fit residual "
          f"{np.mean(residuals):.2f} deg")
    _, held, _ = evaluate(rig, seeds, identity=args.identity, **run)
    print(f"held-out face {args.identity}: calibrated per-fixation mean yaw 0-30 {held['fix_0_30']:.2f} deg vs tuning "
          f"{cal['fix_0_30']:.2f} (gap {held['fix_0_30'] - cal['fix_0_30']:+.2f} deg), coverage {held['coverage']:.3f}; "
          "camera-relative yaw " + ", ".join(f"{b} {e:.2f}" for b, (e, _) in held["cam"].items()))
    relief = {DEPTH_GAIN: cal["fix_0_30"]}
    for g in [float(x) for x in args.reliefs.split(",")] if not args.quick else []:
        if g != DEPTH_GAIN:
            relief[g] = evaluate(rig, seeds, depth_gain=g, **run)[1]["fix_0_30"]
    spread = max(relief.values()) - min(relief.values()) if len(relief) > 1 else float("nan")
    print("head relief: " + ", ".join(f"{g:g}: {e:.2f} deg" for g, e in sorted(relief.items()))
          + f"; spread {spread:.2f} deg (a figure that holds only at the relief MediaPipe agrees with is not about children)")
    r2 = lambda x: None if not np.isfinite(x) else round(float(x), 3)  # noqa: E731
    print(json.dumps({"fix_err_deg_yaw0": r2(cal["fix"][0]), "fix_err_deg_yaw15": r2(cal["fix"][15]),
                      "fix_err_deg_yaw30": r2(cal["fix"][30]), "fix_err_deg_yaw45": r2(cal["fix"][45]),
                      "frame_err_deg_yaw0_30": r2(cal["frame_0_30"]), "fix_err_mean_deg_yaw0_30": r2(cal["fix_0_30"]),
                      "coverage": r2(cal["coverage"]), "fix_err_mean_deg_yaw0_30_heldout": r2(held["fix_0_30"]),
                      "fix_err_relief_spread_deg": r2(spread)}))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
