"""Gaze calibration benchmark: the wizard's 9-target procedure on the rendered twin, through the
real perception stages (face -> selector -> gaze), uncalibrated vs calibrated gaze error.

The twin's ``gaze_eval`` session (a child fixating 26 targets, saccades between) is replayed
through the perception stages with the anatomical default parameters. For 9 of its fixations
(every third) the wizard's recording is rebuilt as the wizard would see it: the frames from the
end of the previous fixation to the end of this one (saccade included), with the observed eye
features exactly as the gaze stage computes them (frontalised, rigid eye placement, 3D eye-model
inputs), head pose and gaze origin, and the target's position. ``calibrate_gaze`` (fixation
detection >= 0.5 s, then the Eq. (2) fit) gives the child's parameters; the session is replayed
again with them. Error = angle between the gaze stage's ray and the true visual axis on the
other fixations' frames; the uncalibrated pass is the in-process baseline.
Last line: JSON with gaze_err_uncal_deg, gaze_err_cal_deg.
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
from gazetable.calibration.gaze_model import DEFAULT_PARAMS, GazeModelParams  # noqa: E402
from gazetable.calibration.gaze_procedure import TargetRecording, calibrate_gaze  # noqa: E402
from gazetable.core.camera import CameraModel  # noqa: E402
from gazetable.core.geometry import angle_between_deg  # noqa: E402
from gazetable.core.rig import Rig, default_rig, load_rig  # noqa: E402
from gazetable.service.perception import build_perception_stages  # noqa: E402
from gazetable.service.perception.features import eye_feature_list, head_pose_table  # noqa: E402
from gazetable.service.stage import FrameContext  # noqa: E402

logger = logging.getLogger(__name__)


def stage_camera(rig: Rig, obs, fs) -> CameraModel:
    """The camera model the gaze stage uses for this observation (scaled to the frame's size)."""
    cam = rig.sensor(obs.sensor_id).camera
    frame = fs.frames.get(obs.sensor_id)
    if frame is not None and frame.image is not None and frame.image.shape[1::-1] != (cam.width, cam.height):
        cam = cam.scaled(frame.image.shape[1], frame.image.shape[0])
    return cam


def replay(rig: Rig, session: Path, params: GazeModelParams) -> tuple[list[dict], list[dict]]:
    """One pass of the perception stages: per-frame observations (features, head, ray) and truth."""
    stages = build_perception_stages(rig, params=params)
    rows, truths = [], []
    try:
        for fs, truth in pt.framesets(session):
            ctx = FrameContext(fs, rig)
            for st in stages:
                st.process(fs, ctx)
            obs = ctx.faces.get(ctx.selected_sensor) if ctx.selected_sensor else None
            row = {"t_ns": fs.t_ref_ns, "h": np.full(2, np.nan), "v": np.full(2, np.nan), "R": np.eye(3),
                   "origin": np.full(3, np.nan), "dir": None, "anchor": np.full((2, 3), np.nan),
                   "ray": np.full((2, 3), np.nan)}
            if obs is not None and ctx.gaze is not None and ctx.gaze.source == "face":
                # The features exactly as the gaze stage computes them (frontalised with the frame's
                # camera, 3D eye inputs), so the wizard fits the model the stage runs.
                for f in eye_feature_list(obs, camera=stage_camera(rig, obs, fs) if stages[2].frontalise else None,
                                          mesh_mm=stages[2].mesh_mm):
                    k = 0 if f.eye == "left" else 1
                    row["h"][k], row["v"][k] = f.h, f.v
                    if f.anchor_head_mm is not None and f.ray_head is not None:
                        row["anchor"][k], row["ray"][k] = f.anchor_head_mm, f.ray_head
                row["R"] = head_pose_table(obs, rig.sensor(obs.sensor_id).T_table_sensor).R
                row["origin"] = np.asarray(ctx.gaze.origin_mm, dtype=float)
                row["dir"] = np.asarray(ctx.gaze.direction, dtype=float)
            rows.append(row)
            truths.append(truth)
    finally:
        for st in stages:
            st.close()
    return rows, truths


def recordings(rows: list[dict], truths: list[dict], fix: np.ndarray, calib_ids: list[int]) -> list[TargetRecording]:
    """What the wizard records for each calibration target: previous fixation's end -> this end."""
    out = []
    for f in calib_ids:
        idx = np.flatnonzero(fix == f)
        prev = np.flatnonzero((fix >= 0) & (fix < f))
        start = int(prev[-1]) + 1 if prev.size else 0
        sel = range(start, int(idx[-1]) + 1)
        target = np.asarray(pt.common(truths[idx[0]])["gaze"]["fixation_point_mm"], dtype=float)
        out.append(TargetRecording(f"fix{f:02d}", target, np.array([rows[i]["t_ns"] for i in sel], dtype=np.int64),
                                   np.array([rows[i]["h"] for i in sel]), np.array([rows[i]["v"] for i in sel]),
                                   np.array([rows[i]["origin"] for i in sel]), np.array([rows[i]["R"] for i in sel]),
                                   np.array([rows[i]["anchor"] for i in sel]), np.array([rows[i]["ray"] for i in sel])))
    return out


def errors(rows: list[dict], truths: list[dict], fix: np.ndarray, test_ids: set[int]) -> list[float]:
    out = []
    for r, t, f in zip(rows, truths, fix):
        gt = pt.gaze_truth(t)
        if f in test_ids and gt is not None and r["dir"] is not None:
            out.append(float(angle_between_deg(r["dir"], gt[1])))
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="seed 0 only (< 60 s once the twin session is rendered and cached)")
    ap.add_argument("--scenario", default="gaze_eval", help="twin scenario with fixations")
    ap.add_argument("--rig", type=Path, default=None, help="rig file (default: the twin's)")
    ap.add_argument("--seed", type=int, default=None, help="only this seed (default 0-2; --quick 0)")
    ap.add_argument("--fps", type=float, default=6.0, help="render rate of the twin session")
    args = ap.parse_args()
    rig = load_rig(args.rig) if args.rig else default_rig()
    seeds = [args.seed] if args.seed is not None else ([0] if args.quick else [0, 1, 2])
    unc, cal = [], []
    for seed in seeds:
        t0 = time.perf_counter()
        session = pt.ensure_session(args.scenario, rig=rig, seed=seed, fps=args.fps, seconds=None)
        rows, truths = replay(rig, session, DEFAULT_PARAMS)
        fix = pt.fixation_ids(truths, fps=args.fps, min_ms=0.0)
        ids = sorted(int(f) for f in set(fix.tolist()) if f >= 0)
        calib = ids[::3][:9]
        res = calibrate_gaze(recordings(rows, truths, fix, calib), child=f"twin{seed}")
        rows_cal, _ = replay(rig, session, res.params)
        test = set(ids) - set(calib)
        e0, e1 = float(np.mean(errors(rows, truths, fix, test))), float(np.mean(errors(rows_cal, truths, fix, test)))
        p = res.params
        print(f"seed {seed}: fit a0={p.a0:.2f} a1={p.a1:.3f} b0={p.b0:.2f} b1={p.b1:.3f} residual "
              f"{res.residual_deg:.2f} deg on {len(res.fixated)} targets (missed {res.missed or 'none'}); "
              f"{len(test)} test fixations: uncalibrated {e0:.2f} deg, calibrated {e1:.2f} deg "
              f"({time.perf_counter() - t0:.0f} s)")
        unc.append(e0)
        cal.append(e1)
    u, c = float(np.mean(unc)), float(np.mean(cal))
    print(f"mean over seeds {seeds}: uncalibrated {u:.2f} deg, calibrated {c:.2f} deg; "
          f"ratio calibrated/uncalibrated (baseline = default parameters) {c / max(u, 1e-9):.2f}")
    print(json.dumps({"gaze_err_uncal_deg": round(u, 3), "gaze_err_cal_deg": round(c, 3)}))


if __name__ == "__main__":
    logging.basicConfig(level=logging.WARNING)
    main()
