"""Gaze calibration benchmark: the wizard's 9-target procedure on the rendered twin, through the
real perception stages (face -> selector -> gaze), uncalibrated vs calibrated gaze error.

Per seed (a twin child with its own kappa and eye looks): the child fixates the 9 calibration
targets (0.57 s each, head still); the face stage's observations give per-frame Eq. (2)
features, the observed head pose and gaze origin, which become the procedure's recordings;
``calibrate_gaze`` fits a0..b1. Then the child fixates held-out test targets and the gaze
stage runs twice on the same frames: with the anatomical default parameters (the in-process
baseline) and with the child's fit. Error = angle between the stage's ray and the true ray.
Last line: JSON with gaze_err_uncal_deg, gaze_err_cal_deg (mean over seeds and test frames).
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

sys.path.insert(0, str(Path(__file__).resolve().parent))
from perception_twin import head_pose, rendered_fixations, target_grid  # noqa: E402

from gazetable.calibration.gaze_procedure import TargetRecording, calibrate_gaze, default_gaze_targets  # noqa: E402
from gazetable.core.geometry import angle_between_deg  # noqa: E402
from gazetable.core.rig import Rig, default_rig, load_rig  # noqa: E402
from gazetable.service.perception import build_perception_stages  # noqa: E402
from gazetable.service.perception.features import eye_feature_list, head_pose_table  # noqa: E402
from gazetable.service.stage import FrameContext  # noqa: E402

logger = logging.getLogger(__name__)
CHILD = "bench-child"
FACE_CAMS = ("face_right", "face_centre", "face_left")


def _run(stages, frameset, rig: Rig, *, child: str | None) -> FrameContext:
    ctx = FrameContext(frameset, rig, child_code=child)
    for st in stages:
        st.process(frameset, ctx)
    return ctx


def calibration_recordings(rig: Rig, stages, *, seed: int, frames_per_fix: int) -> list[TargetRecording]:
    """What the wizard records while the child fixates each default target."""
    targets = default_gaze_targets(rig)
    ids, pts = list(targets), np.array(list(targets.values()))
    rows: dict[int, list[tuple]] = {}
    for fs, truth in rendered_fixations(rig, seed=seed, yaw_deg=0.0, targets=pts, frames_per_fix=frames_per_fix,
                                        sensors=FACE_CAMS + ("oak_child",)):
        ctx = _run(stages, fs, rig, child=None)
        obs = ctx.faces.get(ctx.selected_sensor) if ctx.selected_sensor else None
        h, v = np.full(2, np.nan), np.full(2, np.nan)
        if obs is not None and ctx.gaze is not None:
            for f in eye_feature_list(obs):
                k = 0 if f.eye == "left" else 1
                h[k], v[k] = f.h, f.v
            R = head_pose_table(obs, rig.sensor(obs.sensor_id).T_table_sensor).R
            origin = np.asarray(ctx.gaze.origin_mm, dtype=float)
        else:
            R, origin = np.eye(3), np.full(3, np.nan)
        rows.setdefault(truth.fixation, []).append((truth.t_ns, h, v, origin, R))
    out = []
    for fi, r in rows.items():
        out.append(TargetRecording(ids[fi], pts[fi], np.array([x[0] for x in r], dtype=np.int64),
                                   np.array([x[1] for x in r]), np.array([x[2] for x in r]),
                                   np.array([x[3] for x in r]), np.array([x[4] for x in r])))
    return out


def test_errors(rig: Rig, stages_uncal, stages_cal, *, seed: int, n_targets: int, frames_per_fix: int) -> tuple[float, float]:
    head = head_pose(rig, 0.0)
    targets = target_grid(rig, head, n=n_targets, seed=seed + 100)
    e0, e1 = [], []
    for fs, truth in rendered_fixations(rig, seed=seed, yaw_deg=0.0, targets=targets, frames_per_fix=frames_per_fix,
                                        sensors=FACE_CAMS + ("oak_child",)):
        g0 = _run(stages_uncal, fs, rig, child=None).gaze
        g1 = _run(stages_cal, fs, rig, child=CHILD).gaze
        if g0 is None or g1 is None or g0.source != "face" or g1.source != "face":
            continue
        e0.append(float(angle_between_deg(np.asarray(g0.direction), truth.direction)))
        e1.append(float(angle_between_deg(np.asarray(g1.direction), truth.direction)))
    return float(np.mean(e0)), float(np.mean(e1))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="one seed, fewer test targets (< 60 s)")
    ap.add_argument("--scenario", default="default", help="fixation script (only 'default')")
    ap.add_argument("--rig", type=Path, default=None, help="rig file (default: the twin's)")
    ap.add_argument("--seed", type=int, default=None, help="only this seed (default 0-2)")
    args = ap.parse_args()
    if args.scenario != "default":
        raise SystemExit(f"--scenario: unknown {args.scenario!r}; only 'default'")
    rig = load_rig(args.rig) if args.rig else default_rig()
    seeds = [args.seed] if args.seed is not None else ([0] if args.quick else [0, 1, 2])
    n_test = 4 if args.quick else 8
    unc, cal = [], []
    for seed in seeds:
        t0 = time.perf_counter()
        stages = build_perception_stages(rig)
        recs = calibration_recordings(rig, stages, seed=seed, frames_per_fix=17)
        for st in stages:
            st.close()
        res = calibrate_gaze(recs, child=CHILD)
        s_unc = build_perception_stages(rig)
        s_cal = build_perception_stages(rig, child_params={CHILD: res.params})
        try:
            e0, e1 = test_errors(rig, s_unc, s_cal, seed=seed, n_targets=n_test, frames_per_fix=6)
        finally:
            for st in (*s_unc, *s_cal):
                st.close()
        p = res.params
        print(f"seed {seed}: fit a0={p.a0:.2f} a1={p.a1:.3f} b0={p.b0:.2f} b1={p.b1:.3f} residual "
              f"{res.residual_deg:.2f} deg on {len(res.fixated)} targets (missed {res.missed or 'none'}); test error "
              f"uncalibrated {e0:.2f} deg, calibrated {e1:.2f} deg ({time.perf_counter() - t0:.0f} s)")
        unc.append(e0)
        cal.append(e1)
    u, c = float(np.mean(unc)), float(np.mean(cal))
    print(f"mean over seeds {seeds}: uncalibrated {u:.2f} deg, calibrated {c:.2f} deg; "
          f"ratio calibrated/uncalibrated (baseline = default parameters) {c / max(u, 1e-9):.2f}")
    print(json.dumps({"gaze_err_uncal_deg": round(u, 3), "gaze_err_cal_deg": round(c, 3)}))


if __name__ == "__main__":
    logging.basicConfig(level=logging.WARNING)
    main()
