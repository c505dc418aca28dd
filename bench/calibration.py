"""Calibration benchmark: recover the twin rig's lenses and poses from rendered ChArUco views.

For each seed, the capture plan (the anchor, 4 table placements laid parallel to it, 30 seat
placements: every second a link view tilted back at alternating heights for the overhead unit,
the others aimed over a face camera's image) is rendered through the true rig
(drivers/twin/board.py: distortion, blur, noise); each sensor keeps at most 20 views, the first
in plan order (the protocol's limit, table views included). The depth units' colour views are
calibration stills at ``--still-scale`` x their 640x400 stream (default 2: 1280x800, the same
field of view, the lens K scaled; 1 reproduces the stream-size figures), rendered through the
scaled lens; in the same run they are also rendered at the stream size, and that solve (same
webcam views, same table depth) is the baseline for the still's ratio. The depth units' depth of
the bare table (anchor view, stream size) has the table turned by N(0, 0.1 deg) about the anchor
(the operator's error in laying it parallel to the edges). The board is detected, 1 px Gaussian
noise is added to every detected corner in the image's own pixels (the issue's noise level), and
the wizard's solver runs. Figures per sensor, on the stream-resolution rig: focal and principal
point error (%), position (mm) and rotation (deg) error, before (pose-graph chaining, per-sensor
lenses) and after the joint refinement. Last line: JSON with focal_err_pct_max, pos_err_mm_max,
rot_err_deg_max (worst sensor, worst seed, after refinement, at ``--still-scale``).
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
from gazetable.calibration.stills import STILL_SCALE, camera_at_size, still_size, view_sizes  # noqa: E402
from gazetable.core.camera import CameraModel  # noqa: E402
from gazetable.core.geometry import Pose, rotation_about  # noqa: E402
from gazetable.core.rig import Rig, default_rig, load_rig  # noqa: E402
from gazetable.drivers.twin.board import BoardTexture, render_board, render_table_depth  # noqa: E402

logger = logging.getLogger(__name__)


def _visible(camera: CameraModel, T_cam_board: Pose, corners_mm: np.ndarray) -> int:
    """Board corners in front of, inside and facing ``camera`` (render_board's mask, without rendering)."""
    uv, ok = camera.project(T_cam_board.apply(corners_mm))
    ok &= (uv[:, 0] >= 0) & (uv[:, 0] <= camera.width - 1) & (uv[:, 1] >= 0) & (uv[:, 1] <= camera.height - 1)
    return int(ok.sum()) if float(T_cam_board.R[:, 2] @ T_cam_board.t) > 0 else 0


def render_views(rig: Rig, spec: BoardSpec, *, seed: int, n_seat: int, n_table: int,
                 corner_noise_px: float, depth_noise_mm: float = 8.0, max_views: int = 20, link_every: int = 2,
                 scales: tuple[float, ...] = (1.0,)) -> tuple[dict[float, list[BoardView]], dict[str, np.ndarray]]:
    """Render every placement through every sensor of ``rig`` and detect the board.

    The depth units' colour views are rendered once per entry of ``scales`` (the still's size over
    the stream's: the lens scaled, the same field of view; blur scaled with it, so a still is finer
    sampled but not sharper optics); the webcams' views are shared by all scales. Scale 1.0 draws
    from the run's one generator in the order the previous benches did (its figures reproduce
    them); other scales draw the depth units' views from their own generator.
    Also returns each depth unit's depth of the bare table top at the stream size (taken with the
    anchor view), the table turned by N(0, ALIGN_SIGMA_DEG) about the anchor: the operator lays the
    anchor only about parallel to the table's edges.
    A sensor keeps at most ``max_views`` views (the protocol's limit), the first in plan order.
    """
    rng = np.random.default_rng(1000 + seed)
    still_rng = {k: np.random.default_rng((seed, 2000, int(round(100 * k)))) for k in scales if k != 1.0}
    tex = BoardTexture.charuco(squares_x=spec.squares_x, squares_y=spec.squares_y, square_mm=spec.square_mm,
                               marker_mm=spec.marker_mm, dictionary=spec.dictionary)
    det = BoardDetector(spec)
    corners = corner_points_mm(spec)
    anchor_yaw_deg = float(np.random.default_rng((seed, 7)).normal(0.0, ALIGN_SIGMA_DEG))
    views: dict[float, list[BoardView]] = {k: [] for k in scales}
    count: dict[tuple[float, str], int] = {}
    table_depth: dict[str, np.ndarray] = {}

    def shot(r: np.random.Generator, cam: CameraModel, T_cb: Pose, sid: str, vid: str, blur_scale: float,
             ) -> BoardView | None:
        img, _, _ = render_board(tex, cam, T_cb, blur_sigma_px=blur_scale * float(r.uniform(0.3, 0.6)),
                                 noise_sigma=2.0, gain=float(r.uniform(0.7, 1.0)), rng=r, background_seed=seed)
        v = det.detect(img, sensor_id=sid, view_id=vid)
        if v is None:
            return None
        noisy = v.corners_px + r.normal(0.0, corner_noise_px, size=v.corners_px.shape)
        return BoardView(v.sensor_id, v.view_id, v.ids, noisy, v.image_size, v.sharpness)

    # Seat views aimed over each face camera's image, as the coverage guide asks (nominal rig).
    for pl in capture_plan(spec, child_eye_mm=rig.child_eye_mm, n_seat=n_seat, n_table=n_table, seed=seed,
                           aim=aim_from_rig(rig), link_every=link_every):
        for sid, s in rig.sensors.items():
            T_cb = s.T_table_sensor.inverse() @ pl.T_table_board
            if _visible(s.camera, T_cb, corners) < 6:
                continue  # not in this sensor's view at all: skip the render
            for k in (scales if s.has_depth else (1.0,)):
                if count.get((k, sid), 0) >= max_views:
                    continue
                if k == 1.0:
                    v = shot(rng, s.camera, T_cb, sid, pl.view_id, 1.0)
                else:
                    cam = camera_at_size(s.camera, still_size((s.camera.width, s.camera.height), scale=k),
                                         sensor_id=sid)
                    v = shot(still_rng[k], cam, T_cb, sid, pl.view_id, k)
                if v is None:
                    continue
                for kk in (scales if not s.has_depth else (k,)):
                    views[kk].append(v)
                    count[(kk, sid)] = count.get((kk, sid), 0) + 1
                if pl.kind == "anchor" and s.has_depth and sid not in table_depth:
                    # The table top turned by the operator's error in laying the anchor parallel to its edges.
                    T_ct = s.T_table_sensor.inverse() @ Pose(
                        rotation_about(np.array([0.0, 0.0, 1.0]), anchor_yaw_deg), np.zeros(3))
                    table_depth[sid] = render_table_depth(s.camera, T_ct, table_size_mm=rig.table_size_mm,
                                                          noise_mm=depth_noise_mm, rng=rng)
    return views, table_depth


def lens_errors(est: CameraModel, true: CameraModel) -> tuple[float, float]:
    """(focal error %, principal point error % of the image width)."""
    f = 100.0 * max(abs(est.fx - true.fx) / true.fx, abs(est.fy - true.fy) / true.fy)
    c = 100.0 * float(np.hypot(est.cx - true.cx, est.cy - true.cy)) / true.width
    return f, c


def solve_seed(rig: Rig, spec: BoardSpec, views: list[BoardView], table_depth: dict[str, np.ndarray], *,
               seed: int, use_table_edges: bool = True, compare_no_edges: bool = False) -> dict[str, dict[str, float]]:
    """Solve one seed's views; per-sensor errors on the stream-resolution rig."""
    webcams = {sid: (s.camera.width, s.camera.height) for sid, s in rig.sensors.items() if s.role == "face_cam"}
    sizes = view_sizes(views)
    # The depth units' stored lens at the size of their views (stills: K scaled).
    devices = {sid: camera_at_size(s.camera, sizes.get(sid, (s.camera.width, s.camera.height)), sensor_id=sid)
               for sid, s in rig.sensors.items() if s.role != "face_cam"}
    truth = {sid: s.T_table_sensor for sid, s in rig.sensors.items()}
    sol = solve_rig(views, spec=spec, device_cameras=devices, webcam_sizes=webcams, table_depth_mm=table_depth,
                    seed=seed, use_table_edges=use_table_edges)
    plain = solve_rig(views, spec=spec, device_cameras=devices, webcam_sizes=webcams, table_depth_mm=table_depth,
                      seed=seed, use_table_edges=False) if compare_no_edges and use_table_edges else sol
    plain_err = pose_errors(plain.bundle.T_table_sensor, truth)
    before = pose_errors(sol.T_table_sensor_initial, truth)
    after = pose_errors(sol.bundle.T_table_sensor, truth)
    out: dict[str, dict[str, float]] = {}
    for sid, s in rig.sensors.items():
        def stream(cam: CameraModel) -> CameraModel:
            return camera_at_size(cam, (s.camera.width, s.camera.height), sensor_id=sid)
        f0, c0 = lens_errors(stream(sol.cameras_initial[sid]), s.camera)
        f1, c1 = lens_errors(stream(sol.bundle.cameras[sid]), s.camera)
        out[sid] = {"views": sum(1 for v in views if v.sensor_id == sid), "width": sizes.get(sid, (0, 0))[0],
                    "focal_before": f0, "focal_after": f1, "pp_before": c0, "pp_after": c1,
                    "pos_before": before[sid][0], "pos_after": after[sid][0],
                    "rot_before": before[sid][1], "rot_after": after[sid][1],
                    "rms_after": sol.bundle.rms_after_px[sid],
                    "pos_no_edges": plain_err[sid][0], "rot_no_edges": plain_err[sid][1],
                    "focal_no_edges": lens_errors(stream(plain.bundle.cameras[sid]), s.camera)[0]}
    return out


def run_seed(rig: Rig, spec: BoardSpec, *, seed: int, n_seat: int, n_table: int, scales: tuple[float, ...],
             link_every: int = 2, use_table_edges: bool = True,
             compare_no_edges: bool = False) -> dict[float, dict[str, dict[str, float]]]:
    t0, c0_s = time.perf_counter(), time.process_time()
    views, table_depth = render_views(rig, spec, seed=seed, n_seat=n_seat, n_table=n_table, corner_noise_px=1.0,
                                      link_every=link_every, scales=scales)
    t1, c1_s = time.perf_counter(), time.process_time()
    res = {k: solve_seed(rig, spec, views[k], table_depth, seed=seed, use_table_edges=use_table_edges,
                         compare_no_edges=compare_no_edges) for k in scales}
    t2, c2_s = time.perf_counter(), time.process_time()
    print(f"seed {seed}: {', '.join(f'{len(views[k])} detections at still scale {k:g}' for k in scales)}; "
          f"rendered+detected in {t1 - t0:.1f} s ({c1_s - c0_s:.1f} s CPU), {len(scales)} solve(s) in "
          f"{t2 - t1:.1f} s ({c2_s - c1_s:.1f} s CPU)")
    for k in scales:
        print(f" still scale {k:g} (depth units' colour views at {k:g}x the stream):")
        for sid, r in res[k].items():
            extra = f"  (no table edges: {r['pos_no_edges']:.2f} mm, {r['rot_no_edges']:.3f} deg)" \
                if compare_no_edges else ""
            print(f"  {sid:12s} {r['width']:4.0f} px wide, views {r['views']:2.0f}  focal {r['focal_before']:.3f}% -> "
                  f"{r['focal_after']:.3f}%  pp {r['pp_before']:.3f}% -> {r['pp_after']:.3f}%  pos "
                  f"{r['pos_before']:6.2f} -> {r['pos_after']:5.2f} mm  rot {r['rot_before']:.3f} -> "
                  f"{r['rot_after']:.3f} deg  rms {r['rms_after']:.2f} px{extra}")
    return res


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="seed 0 only, fewer views (< 60 s)")
    ap.add_argument("--scenario", default="default", help="capture plan (only 'default' exists)")
    ap.add_argument("--rig", type=Path, default=None, help="true rig file (default: the twin's)")
    ap.add_argument("--seed", type=int, default=None, help="run only this seed (default: 0-4)")
    ap.add_argument("--still-scale", type=float, default=STILL_SCALE,
                    help="depth units' calibration stills over the stream size (1.0: the stream itself)")
    ap.add_argument("--no-baseline", action="store_true", help="skip the in-run 1x (stream-size) solve")
    ap.add_argument("--link-every", type=int, default=2, help="every N-th seat placement is a link view")
    ap.add_argument("--n-seat", type=int, default=None, help="seat placements in the plan (default 30, quick 20)")
    ap.add_argument("--no-table-edges", action="store_true", help="final solve without the table edges' yaw prior")
    ap.add_argument("--compare-no-edges", action="store_true", help="also solve without the table edges")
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
    main_k = float(args.still_scale)
    scales = (main_k,) if args.no_baseline or main_k == 1.0 else (1.0, main_k)
    runs = [run_seed(rig, spec, seed=s, n_seat=n_seat, n_table=n_table, scales=scales, link_every=args.link_every,
                     use_table_edges=not args.no_table_edges, compare_no_edges=args.compare_no_edges)
            for s in seeds]

    def worst(key: str, k: float, *, webcams_only: bool = False) -> float:
        return max(run[k][sid][key] for run in runs for sid in run[k]
                   if not webcams_only or rig.sensors[sid].role == "face_cam")
    for k in scales:
        f0, f1 = worst("focal_before", k, webcams_only=True), worst("focal_after", k, webcams_only=True)
        p0, p1 = worst("pos_before", k), worst("pos_after", k)
        r0, r1 = worst("rot_before", k), worst("rot_after", k)
        print(f"still scale {k:g}, worst over seeds {seeds}: focal {f0:.3f}% -> {f1:.3f}% (goal 0.5), position "
              f"{p0:.2f} -> {p1:.2f} mm (goal 3), rotation {r0:.3f} -> {r1:.3f} deg (goal 0.3); ratio after/before "
              f"(pose-graph chaining): {f1 / max(f0, 1e-9):.2f}, {p1 / max(p0, 1e-9):.2f}, {r1 / max(r0, 1e-9):.2f}")
        if args.compare_no_edges:
            print(f"  without the table edges: focal {worst('focal_no_edges', k, webcams_only=True):.3f}%, "
                  f"position {worst('pos_no_edges', k):.2f} mm, rotation {worst('rot_no_edges', k):.3f} deg")
    if len(scales) == 2:
        ratio = {key: worst(key, main_k, webcams_only=key.startswith("focal")) /
                 max(worst(key, 1.0, webcams_only=key.startswith("focal")), 1e-9)
                 for key in ("focal_after", "pos_after", "rot_after")}
        print(f"ratio still scale {main_k:g} / 1 (baseline = stream-size views, same run): focal "
              f"{ratio['focal_after']:.2f}, position {ratio['pos_after']:.2f}, rotation {ratio['rot_after']:.2f}")
    print(json.dumps({"focal_err_pct_max": round(worst("focal_after", main_k, webcams_only=True), 4),
                      "pos_err_mm_max": round(worst("pos_after", main_k), 3),
                      "rot_err_deg_max": round(worst("rot_after", main_k), 4)}))


if __name__ == "__main__":
    logging.basicConfig(level=logging.WARNING)
    main()
