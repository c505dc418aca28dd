"""Intrinsics, the pose graph and the joint refinement on exactly projected corners (+ noise)."""

from __future__ import annotations

import numpy as np
import pytest

from gazetable.calibration.board import BoardSpec, corner_points_mm
from gazetable.calibration.detect import BoardView
from gazetable.calibration.errors import CalibrationError
from gazetable.calibration.intrinsics import calibrate_intrinsics, coverage_advice, coverage_grid, select_views
from gazetable.calibration.plan import capture_plan, seat_pose
from gazetable.calibration.posegraph import connectivity
from gazetable.calibration.solve import pose_errors, rig_from_solution, solve_rig
from gazetable.core.camera import CameraModel
from gazetable.core.rig import Rig, default_rig, load_rig, save_rig
from gazetable.drivers.twin.board import render_table_depth

SPEC = BoardSpec()


def project_views(rig: Rig, *, noise_px: float, seed: int = 0, n_seat: int = 16, n_table: int = 4,
                  aim: dict | None = None) -> list[BoardView]:
    """What a perfect detector would report (visible, front-facing corners) plus Gaussian noise."""
    rng = np.random.default_rng(seed)
    obj = corner_points_mm(SPEC)
    views = []
    for pl in capture_plan(SPEC, child_eye_mm=rig.child_eye_mm, n_seat=n_seat, n_table=n_table, seed=seed, aim=aim):
        for sid, s in rig.sensors.items():
            T_cb = s.T_table_sensor.inverse() @ pl.T_table_board
            if T_cb.R[:, 2] @ T_cb.t <= 0:
                continue  # the back of the board
            uv, ok = s.camera.project(T_cb.apply(obj))
            ok &= (uv[:, 0] > 2) & (uv[:, 0] < s.camera.width - 3) & (uv[:, 1] > 2) & (uv[:, 1] < s.camera.height - 3)
            # Grazing views are not detected by a real detector either.
            if ok.sum() < 8 or abs(T_cb.R[2, 2]) < 0.35:
                continue
            ids = np.flatnonzero(ok)
            views.append(BoardView(sid, pl.view_id, ids, uv[ids] + rng.normal(0, noise_px, (ids.size, 2)),
                                   (s.camera.width, s.camera.height), 100.0))
    return views


def _split(rig: Rig) -> tuple[dict[str, CameraModel], dict[str, tuple[int, int]]]:
    devices = {sid: s.camera for sid, s in rig.sensors.items() if s.role != "face_cam"}
    webcams = {sid: (s.camera.width, s.camera.height) for sid, s in rig.sensors.items() if s.role == "face_cam"}
    return devices, webcams


def test_intrinsics_recover_the_lens() -> None:
    rig = default_rig()
    views = [v for v in project_views(rig, noise_px=0.2) if v.sensor_id == "face_centre"]
    cam = rig.sensors["face_centre"].camera
    res = calibrate_intrinsics(views, spec=SPEC, sensor_id="face_centre", image_size=(cam.width, cam.height))
    assert abs(res.camera.fx - cam.fx) / cam.fx < 0.005
    assert abs(res.camera.cx - cam.cx) < 8 and res.rms_px < 0.4


def test_too_few_and_degenerate_views_say_what_to_do() -> None:
    rig = default_rig()
    cam = rig.sensors["face_centre"].camera
    views = [v for v in project_views(rig, noise_px=0.2) if v.sensor_id == "face_centre"]
    with pytest.raises(CalibrationError, match="usable view") as e:
        calibrate_intrinsics(views[:3], spec=SPEC, sensor_id="face_centre", image_size=(cam.width, cam.height))
    assert "capture" in e.value.todo
    with pytest.raises(CalibrationError, match="no board found"):
        calibrate_intrinsics([], spec=SPEC, sensor_id="face_centre", image_size=(cam.width, cam.height))
    # Fronto-parallel boards only: the board faces the camera squarely at several distances.
    T_ts = rig.sensors["face_centre"].T_table_sensor
    flat = []
    obj = corner_points_mm(SPEC)
    for k, dist in enumerate(np.linspace(350, 600, 8)):
        centre = T_ts.apply(np.array([(k % 3 - 1) * 40.0, (k % 2) * 30.0, dist]))
        T = seat_pose(SPEC, centre_mm=centre, tilt_back_deg=-11.5, yaw_deg=0.0)  # camera is pitched ~11.5 deg up
        uv, _ = cam.project((T_ts.inverse() @ T).apply(obj))
        flat.append(BoardView("face_centre", f"f{k}", np.arange(len(obj)), uv, (cam.width, cam.height), 100.0))
    with pytest.raises(CalibrationError, match="degenerate") as e:
        calibrate_intrinsics(flat, spec=SPEC, sensor_id="face_centre", image_size=(cam.width, cam.height))
    assert "tilted" in e.value.todo


def test_blurred_and_duplicate_views_are_rejected() -> None:
    views = [v for v in project_views(default_rig(), noise_px=0.2) if v.sensor_id == "face_centre"][:6]
    dup = BoardView("face_centre", "dup", views[0].ids, views[0].corners_px + 0.5, views[0].image_size, 100.0)
    blur = BoardView("face_centre", "blur", views[1].ids, views[1].corners_px, views[1].image_size, 5.0)
    kept, rejected = select_views(views + [dup, blur])
    reasons = dict(rejected)
    assert len(kept) == 6 and "duplicate" in reasons["dup"] and "blurred" in reasons["blur"]


def test_coverage_guide_names_empty_regions() -> None:
    v = BoardView("s", "v", np.arange(3), np.array([[10.0, 10.0], [20.0, 15.0], [30.0, 12.0]]), (1280, 720))
    grid = coverage_grid([v], image_size=(1280, 720))
    assert grid.sum() == 3 and grid[0, 0] == 3
    advice = coverage_advice(grid)
    assert "bottom-right" in advice and "top-left" not in advice


def test_joint_solve_recovers_all_five_sensors(tmp_path) -> None:
    rig = default_rig()
    views = project_views(rig, noise_px=0.3)
    devices, webcams = _split(rig)
    s = rig.sensors["oak_table"]
    table = {"oak_table": render_table_depth(s.camera, s.T_table_sensor.inverse(), table_size_mm=rig.table_size_mm,
                                             noise_mm=5.0)}
    truth = {sid: s.T_table_sensor for sid, s in rig.sensors.items()}
    sol = solve_rig(views, spec=SPEC, device_cameras=devices, webcam_sizes=webcams, table_depth_mm=table)
    errs = pose_errors(sol.bundle.T_table_sensor, truth)
    assert set(errs) == set(rig.sensors)
    for sid, (pos_mm, rot_deg) in errs.items():
        assert pos_mm < 6.0 and rot_deg < 0.8, (sid, pos_mm, rot_deg)
    # The joint refinement beats chaining and the table plane beats the anchor board alone.
    chained = pose_errors(sol.T_table_sensor_initial, truth)
    assert max(e[0] for e in errs.values()) < 0.5 * max(e[0] for e in chained.values())
    no_plane = solve_rig(views, spec=SPEC, device_cameras=devices, webcam_sizes=webcams)
    assert errs["oak_table"][1] < pose_errors(no_plane.bundle.T_table_sensor, truth)["oak_table"][1]
    assert max(sol.bundle.rms_after_px.values()) < 0.6
    out = rig_from_solution(rig, sol, date="2026-12-13")
    save_rig(out, tmp_path / "rig.toml")
    back = load_rig(tmp_path / "rig.toml")
    assert back.software.startswith("gazetable") and back.sensors["face_left"].rms_px > 0
    back.require(sorted(rig.sensors))


def test_unconnected_sensor_is_named_with_advice() -> None:
    rig = default_rig()
    views = project_views(rig, noise_px=0.3)
    # face_right keeps only views nobody else sees -> it cannot be linked.
    others = {(v.view_id) for v in views if v.sensor_id != "face_right"}
    views = [v for v in views if v.sensor_id != "face_right" or v.view_id not in others]
    conn = connectivity(views, sorted(rig.sensors))
    assert conn.unconnected == ["face_right"] and "face_right" in conn.advice[0]
    devices, webcams = _split(rig)
    webcams.pop("face_right")
    cams = {**devices}
    with pytest.raises(CalibrationError, match="not connected|no board"):
        solve_rig(views, spec=SPEC, device_cameras={**cams, "face_right": rig.sensors["face_right"].camera},
                  webcam_sizes=webcams)
    no_anchor = [v for v in views if v.view_id != "table"]
    assert "table centre" in connectivity(no_anchor, sorted(rig.sensors)).advice[0]


def _empty_regions(views: list[BoardView], sid: str) -> int:
    grid = coverage_grid([v for v in views if v.sensor_id == sid], image_size=(1280, 720))
    return coverage_advice(grid).count("-")


def test_aimed_seat_views_cover_each_webcam_image() -> None:
    from gazetable.calibration.plan import aim_from_rig

    rig = default_rig()
    plain = project_views(rig, noise_px=0.0, n_seat=18)
    aimed = project_views(rig, noise_px=0.0, n_seat=18, aim=aim_from_rig(rig))
    for sid in ("face_right", "face_centre", "face_left"):
        assert _empty_regions(aimed, sid) <= 1, (sid, _empty_regions(aimed, sid))
        assert _empty_regions(aimed, sid) <= _empty_regions(plain, sid)
    assert sum(_empty_regions(aimed, s) for s in ("face_right", "face_left")) < \
        sum(_empty_regions(plain, s) for s in ("face_right", "face_left"))
    instr = [p.instruction for p in capture_plan(SPEC, child_eye_mm=rig.child_eye_mm, aim=aim_from_rig(rig))]
    assert any("face_left's image" in t for t in instr) and any("parallel to the table" in t for t in instr)


def test_radial_lens_model_and_aligned_table_boards() -> None:
    rig = default_rig()
    views = project_views(rig, noise_px=1.0, seed=3)
    devices, webcams = _split(rig)
    truth = {sid: s.T_table_sensor for sid, s in rig.sensors.items()}
    sol = solve_rig(views, spec=SPEC, device_cameras=devices, webcam_sizes=webcams)
    for sid in webcams:  # square pixels and no tangential terms, in both steps
        for cam in (sol.intrinsics[sid].camera, sol.bundle.cameras[sid]):
            assert cam.fx == pytest.approx(cam.fy) and cam.dist[2] == 0.0 and cam.dist[3] == 0.0
    own = [v for v in views if v.sensor_id == "face_left"]
    full = calibrate_intrinsics(own, spec=SPEC, sensor_id="face_left", image_size=webcams["face_left"],
                                lens_model="full")
    assert full.camera.fx != full.camera.fy and full.camera.dist[2] != 0.0
    # The aligned table boards hold the table frame's yaw: without their prior the overhead
    # unit's rotation rests on the anchor's 24 corners alone.
    free = solve_rig(views, spec=SPEC, device_cameras=devices, webcam_sizes=webcams, aligned_views=set())
    tied = pose_errors(sol.bundle.T_table_sensor, truth)["oak_table"][1]
    assert tied < pose_errors(free.bundle.T_table_sensor, truth)["oak_table"][1]
    with pytest.raises(ValueError, match="lens_model"):
        solve_rig(views, spec=SPEC, device_cameras=devices, webcam_sizes=webcams, lens_model="fisheye")
