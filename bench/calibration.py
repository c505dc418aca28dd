"""Calibration benchmark: recover the twin rig's lenses and poses from rendered ChArUco views.

For each seed, the capture plan (the anchor, 4 table placements laid parallel to it, 30 seat
placements: every second a link view tilted back at alternating heights for the overhead unit,
the others aimed over a face camera's image) is rendered through the true rig
(drivers/twin/board.py: distortion, blur, noise); each sensor keeps at most 20 views, the first
in plan order (the protocol's limit, table views included). The depth units' depth of the bare
table (anchor view) has the table turned by N(0, 0.1 deg) about the anchor (the operator's error
in laying it parallel to the edges). The board is detected, 1 px Gaussian noise is added to
every detected corner (the issue's noise level), and the wizard's solver runs. Figures per
sensor: focal and principal point error (%), position (mm) and rotation (deg) error, before
(pose-graph chaining, per-sensor lenses) and after the joint refinement; the "before" run is the
in-process baseline for the ratio. A second solve without the table edges' yaw prior is printed
beside it. Last line: JSON with focal_err_pct_max, pos_err_mm_max, rot_err_deg_max (worst
sensor, worst seed, after refinement).
"""

from __future__ import annotations

import os

os.environ["DEPTHAI_PROTOCOL"] = "usb"
os.environ["DEPTHAI_TELEMETRY"] = "0"

import argparse  # noqa: E402
import json  # noqa: E402
import logging  # noqa: E402
import time  # noqa: E402
from pathlib import Path  # noqa: E402

import numpy as np  # noqa: E402

from gazetable.calibration.board import BoardSpec, corner_points_mm  # noqa: E402
from gazetable.calibration.detect import BoardDetector, BoardView  # noqa: E402
from gazetable.calibration.plan import ALIGN_SIGMA_DEG, aim_from_rig, capture_plan  # noqa: E402
from gazetable.calibration.solve import pose_errors, solve_rig  # noqa: E402
from gazetable.core.camera import CameraModel  # noqa: E402
from gazetable.core.geometry import Pose, rotation_about  # noqa: E402
from gazetable.core.rig import Rig, default_rig, load_rig  # noqa: E402
from gazetable.drivers.twin.board import BoardTexture, render_board, render_table_depth  # noqa: E402

logger = logging.getLogger(__name__)


def render_views(rig: Rig, spec: BoardSpec, *, seed: int, n_seat: int, n_table: int,
                 corner_noise_px: float, depth_noise_mm: float = 8.0,
                 max_views: int = 20, link_every: int = 2) -> tuple[list[BoardView], dict[str, np.ndarray]]:
    """Render every placement through every sensor of ``rig`` and detect the board.

    Also returns each depth unit's depth of the bare table top (taken with the anchor view), the
    table turned by N(0, ALIGN_SIGMA_DEG) about the anchor: the operator lays the anchor only
    about parallel to the table's edges.
    A sensor keeps at most ``max_views`` views (the protocol's limit), the first in plan order.
    """
    rng = np.random.default_rng(1000 + seed)
    tex = BoardTexture.charuco(squares_x=spec.squares_x, squares_y=spec.squares_y, square_mm=spec.square_mm,
                               marker_mm=spec.marker_mm, dictionary=spec.dictionary)
    det = BoardDetector(spec)
    corners = corner_points_mm(spec)
    anchor_yaw_deg = float(np.random.default_rng((seed, 7)).normal(0.0, ALIGN_SIGMA_DEG))
    views: list[BoardView] = []
    table_depth: dict[str, np.ndarray] = {}
    # Seat views aimed over each face camera's image, as the coverage guide asks (nominal rig).
    for pl in capture_plan(spec, child_eye_mm=rig.child_eye_mm, n_seat=n_seat, n_table=n_table, seed=seed,
                           aim=aim_from_rig(rig), link_every=link_every):
        for sid, s in rig.sensors.items():
            if sum(1 for v in views if v.sensor_id == sid) >= max_views:
                continue
            T_cb = s.T_table_sensor.inverse() @ pl.T_table_board
            _, _, vis = render_board(tex, s.camera, T_cb, corners_mm=corners)
            if vis.sum() < 6:
                continue  # not in this sensor's view at all: skip the render
            img, _, _ = render_board(tex, s.camera, T_cb, blur_sigma_px=float(rng.uniform(0.3, 0.6)),
                                     noise_sigma=2.0, gain=float(rng.uniform(0.7, 1.0)), rng=rng,
                                     background_seed=seed)
            v = det.detect(img, sensor_id=sid, view_id=pl.view_id)
            if v is None:
                continue
            noisy = v.corners_px + rng.normal(0.0, corner_noise_px, size=v.corners_px.shape)
            views.append(BoardView(v.sensor_id, v.view_id, v.ids, noisy, v.image_size, v.sharpness))
            if pl.kind == "anchor" and s.has_depth:
                # The table top turned by the operator's error in laying the anchor parallel to its edges.
                T_ct = s.T_table_sensor.inverse() @ Pose(rotation_about(np.array([0.0, 0.0, 1.0]), anchor_yaw_deg),
                                                         np.zeros(3))
                table_depth[sid] = render_table_depth(s.camera, T_ct, table_size_mm=rig.table_size_mm,
                                                      noise_mm=depth_noise_mm, rng=rng)
    return views, table_depth


def lens_errors(est: CameraModel, true: CameraModel) -> tuple[float, float]:
    """(focal error %, principal point error % of the image width)."""
    f = 100.0 * max(abs(est.fx - true.fx) / true.fx, abs(est.fy - true.fy) / true.fy)
    c = 100.0 * float(np.hypot(est.cx - true.cx, est.cy - true.cy)) / true.width
    return f, c


def run_seed(rig: Rig, spec: BoardSpec, *, seed: int, n_seat: int, n_table: int,
             link_every: int = 2, use_table_edges: bool = True) -> dict[str, dict[str, float]]:
    t0, c0_s = time.perf_counter(), time.process_time()
    views, table_depth = render_views(rig, spec, seed=seed, n_seat=n_seat, n_table=n_table, corner_noise_px=1.0,
                                      link_every=link_every)
    t1, c1_s = time.perf_counter(), time.process_time()
    webcams = {sid: (s.camera.width, s.camera.height) for sid, s in rig.sensors.items() if s.role == "face_cam"}
    devices = {sid: s.camera for sid, s in rig.sensors.items() if s.role != "face_cam"}
    truth = {sid: s.T_table_sensor for sid, s in rig.sensors.items()}
    # Without the table edges' yaw prior: the in-process comparison for it.
    plain = solve_rig(views, spec=spec, device_cameras=devices, webcam_sizes=webcams, table_depth_mm=table_depth,
                      seed=seed, use_table_edges=False)
    plain_err = pose_errors(plain.bundle.T_table_sensor, truth)
    sol = solve_rig(views, spec=spec, device_cameras=devices, webcam_sizes=webcams, table_depth_mm=table_depth,
                    seed=seed) if use_table_edges else plain
    t2, c2_s = time.perf_counter(), time.process_time()
    before = pose_errors(sol.T_table_sensor_initial, truth)
    after = pose_errors(sol.bundle.T_table_sensor, truth)
    out: dict[str, dict[str, float]] = {}
    for sid, s in rig.sensors.items():
        f0, c0 = lens_errors(sol.cameras_initial[sid], s.camera)
        f1, c1 = lens_errors(sol.bundle.cameras[sid], s.camera)
        n_views = sum(1 for v in views if v.sensor_id == sid)
        out[sid] = {"views": n_views, "focal_before": f0, "focal_after": f1, "pp_before": c0, "pp_after": c1,
                    "pos_before": before[sid][0], "pos_after": after[sid][0],
                    "rot_before": before[sid][1], "rot_after": after[sid][1],
                    "rms_after": sol.bundle.rms_after_px[sid],
                    "pos_no_edges": plain_err[sid][0], "rot_no_edges": plain_err[sid][1],
                    "focal_no_edges": lens_errors(plain.bundle.cameras[sid], s.camera)[0]}
    print(f"seed {seed}: {len(views)} detections; rendered+detected in "
          f"{t1 - t0:.1f} s ({c1_s - c0_s:.1f} s CPU), solved twice in {t2 - t1:.1f} s ({c2_s - c1_s:.1f} s CPU)")
    for sid, r in out.items():
        print(f"  {sid:12s} views {r['views']:2.0f}  focal {r['focal_before']:.3f}% -> {r['focal_after']:.3f}%  "
              f"pp {r['pp_before']:.3f}% -> {r['pp_after']:.3f}%  pos {r['pos_before']:6.2f} -> {r['pos_after']:5.2f} mm"
              f"  rot {r['rot_before']:.3f} -> {r['rot_after']:.3f} deg  rms {r['rms_after']:.2f} px  "
              f"(no table edges: {r['pos_no_edges']:.2f} mm, {r['rot_no_edges']:.3f} deg)")
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="seed 0 only, fewer views (< 60 s)")
    ap.add_argument("--scenario", default="default", help="capture plan (only 'default' exists)")
    ap.add_argument("--rig", type=Path, default=None, help="true rig file (default: the twin's)")
    ap.add_argument("--seed", type=int, default=None, help="run only this seed (default: 0-4)")
    ap.add_argument("--link-every", type=int, default=2, help="every N-th seat placement is a link view")
    ap.add_argument("--n-seat", type=int, default=None, help="seat placements in the plan (default 30, quick 20)")
    ap.add_argument("--no-table-edges", action="store_true", help="final solve without the table edges' yaw prior")
    args = ap.parse_args()
    if args.scenario != "default":
        raise SystemExit(f"--scenario: unknown {args.scenario!r}; only 'default'")
    rig = load_rig(args.rig) if args.rig else default_rig()
    spec = BoardSpec()
    seeds = [args.seed] if args.seed is not None else ([0] if args.quick else [0, 1, 2, 3, 4])
    # More seat placements than any sensor may keep: the busy sensors stop at 20 views (plan
    # order) while the side webcams, which miss the boards aimed elsewhere, collect more.
    n_seat, n_table = (20, 3) if args.quick else (30, 4)
    n_seat = args.n_seat or n_seat
    results = [run_seed(rig, spec, seed=s, n_seat=n_seat, n_table=n_table, link_every=args.link_every,
                        use_table_edges=not args.no_table_edges) for s in seeds]

    def worst(key: str, *, webcams_only: bool = False) -> float:
        return max(r[sid][key] for r in results for sid in r
                   if not webcams_only or rig.sensors[sid].role == "face_cam")
    f0, f1 = worst("focal_before", webcams_only=True), worst("focal_after", webcams_only=True)
    p0, p1 = worst("pos_before"), worst("pos_after")
    r0, r1 = worst("rot_before"), worst("rot_after")
    print(f"worst over seeds {seeds}: focal {f0:.3f}% -> {f1:.3f}% (goal 0.5), position {p0:.2f} -> {p1:.2f} mm "
          f"(goal 3), rotation {r0:.3f} -> {r1:.3f} deg (goal 0.3)")
    print(f"without the table edges: focal {worst('focal_no_edges', webcams_only=True):.3f}%, "
          f"position {worst('pos_no_edges'):.2f} mm, rotation {worst('rot_no_edges'):.3f} deg")
    print(f"ratio after/before (baseline = pose-graph chaining): focal {f1 / max(f0, 1e-9):.2f}, "
          f"position {p1 / max(p0, 1e-9):.2f}, rotation {r1 / max(r0, 1e-9):.2f}")
    print(json.dumps({"focal_err_pct_max": round(f1, 4), "pos_err_mm_max": round(p1, 3),
                      "rot_err_deg_max": round(r1, 4)}))


if __name__ == "__main__":
    logging.basicConfig(level=logging.WARNING)
    main()
