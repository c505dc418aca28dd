"""Camera selection on the twin: face-stage CPU per FrameSet in the tracking stage vs the face
stage on all three cameras every frame (same run, same frames), and how often the chosen camera
is the right one (closest to the face's true forward direction; ties within 5 deg count).

    python bench/selector.py [--quick] [--scenario yaw_sweep,gaze_eval] [--rig FILE] [--seed 0,1,2,3,4]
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
from gazetable.service.perception.selector import CameraSelector, SelectorStage  # noqa: E402
from gazetable.service.pipeline_spec import start_workers  # noqa: E402
from gazetable.service.stage import FrameContext  # noqa: E402

TIE_DEG = 5.0


def camera_offsets_deg(rig, truth: dict) -> dict[str, float] | None:
    """Per face camera: angle between the head's true forward axis and the direction to it."""
    h = pt.common(truth).get("head")
    if not h:
        return None
    R, t = np.asarray(h["R"], dtype=float), np.asarray(h["t_mm"], dtype=float)
    out = {}
    for sid in pt.FACE_CAMS:
        d = rig.sensor(sid).T_table_sensor.t - t
        out[sid] = float(np.degrees(np.arccos(np.clip(R[:, 0] @ d / np.linalg.norm(d), -1.0, 1.0))))
    return out


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--quick", action="store_true", help="seed 0, low frame rate")
    ap.add_argument("--scenario", default="yaw_sweep,gaze_eval")
    ap.add_argument("--rig", default=None)
    ap.add_argument("--seed", default=None, help="comma-separated seeds (default 0-4; --quick: 0)")
    ap.add_argument("--fps", type=float, default=None, help="render rate (default 10; --quick 1 / 2)")
    ap.add_argument("--check-period", type=int, default=10, help="FrameSets between periodic checks (daemon default)")
    ap.add_argument("--background-checks", action="store_true",
                    help="periodic checks in the face stage's worker thread, as the daemon runs them (each "
                         "FrameSet's timing waits for the worker, so its CPU counts)")
    args = ap.parse_args(argv)
    logging.basicConfig(level=logging.WARNING, format="%(levelname)s %(name)s: %(message)s")
    rig = load_rig(args.rig) if args.rig else default_rig()
    seeds = [int(s) for s in args.seed.split(",")] if args.seed else ([0] if args.quick else [0, 1, 2, 3, 4])
    names = [s.strip() for s in args.scenario.split(",") if s.strip()]
    quick_fps = {"yaw_sweep": 1.0, "gaze_eval": 2.0}
    cpu_track = cpu_all = 0.0
    n_sets = right = judged = 0
    runs_per_set: list[int] = []
    switches = 0
    for seed in seeds:
        for name in names:
            fps = args.fps or (quick_fps.get(name, 2.0) if args.quick else 10.0)
            sess = pt.ensure_session(name, rig=rig, seed=seed, fps=fps, seconds=None)
            track_sel = CameraSelector(pt.FACE_CAMS, check_period=args.check_period)
            track = FaceStage(rig, track_sel, background_checks=args.background_checks)
            start_workers(track.workers())  # the face-check worker, as the daemon starts it
            track_stage = SelectorStage(track_sel)
            prev = None
            every_sel = CameraSelector(pt.FACE_CAMS, check_period=1)
            every = FaceStage(rig, every_sel)
            try:
                for fs, truth in pt.framesets(sess):
                    ctx = FrameContext(fs, rig)
                    t0 = time.process_time()
                    track.process(fs, ctx)
                    if track.checks is not None:
                        track.checks.wait_idle()  # results reach the selector with the next FrameSet
                    cpu_track += time.process_time() - t0
                    track_stage.process(fs, ctx)
                    switches += prev is not None and ctx.selected_sensor not in (None, prev)
                    prev = ctx.selected_sensor or prev
                    runs_per_set.append(len(ctx.camera_run.ran) if ctx.camera_run is not None else 0)
                    ctx2 = FrameContext(fs, rig)
                    t0 = time.process_time()
                    every.process(fs, ctx2)
                    cpu_all += time.process_time() - t0
                    every_sel.reset()
                    n_sets += 1
                    off = camera_offsets_deg(rig, truth)
                    if off is None:
                        continue
                    judged += 1
                    chosen = ctx.selected_sensor
                    if chosen is not None and off[chosen] <= min(off.values()) + TIE_DEG:
                        right += 1
            finally:
                track.close()
                every.close()
    speedup = cpu_all / max(cpu_track, 1e-9)
    share = right / max(judged, 1)
    print(f"seeds {seeds}, scenarios {names}: {n_sets} FrameSets")
    print(f"face stage CPU per FrameSet: tracking {1000 * cpu_track / max(n_sets, 1):.1f} ms "
          f"(cameras run: mean {np.mean(runs_per_set):.2f}) vs all cameras every frame (baseline) "
          f"{1000 * cpu_all / max(n_sets, 1):.1f} ms: {speedup:.2f}x cheaper (goal >= 2.5x)")
    print(f"right camera (closest to the face's forward direction, ties within {TIE_DEG:g} deg): "
          f"{right}/{judged} = {100 * share:.1f}% (goal >= 95%); camera switches {switches}; periodic checks "
          f"{'in the worker thread' if args.background_checks else 'inline'}")
    print(json.dumps({"tracking_speedup": round(speedup, 3), "right_camera_share": round(share, 4)}))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
