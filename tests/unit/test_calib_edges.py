"""The table edges' yaw prior and the link views of the capture plan."""

from __future__ import annotations

import numpy as np

from gazetable.calibration.board import BoardSpec, corner_points_mm
from gazetable.calibration.plan import aim_from_rig, capture_plan
from gazetable.calibration.solve import solve_rig, table_edge_direction
from gazetable.core.geometry import Pose, rotation_about
from gazetable.core.rig import default_rig
from gazetable.drivers.twin.board import render_table_depth
from tests.unit.test_calib_solve import _split, project_views

SPEC = BoardSpec()
Z = np.array([0.0, 0.0, 1.0])


def _table_depth(yaw_deg: float, *, noise_mm: float, seed: int = 0) -> np.ndarray:
    s = default_rig().sensors["oak_table"]
    T_ct = s.T_table_sensor.inverse() @ Pose(rotation_about(Z, yaw_deg), np.zeros(3))
    return render_table_depth(s.camera, T_ct, table_size_mm=default_rig().table_size_mm, noise_mm=noise_mm,
                              rng=np.random.default_rng(seed))


def _yaw_in_table_deg(d_sensor: np.ndarray) -> float:
    d = default_rig().sensors["oak_table"].T_table_sensor.R @ d_sensor
    return float(np.degrees(np.arctan2(d[1], d[0])))


def test_table_edges_measure_the_table_yaw() -> None:
    cam = default_rig().sensors["oak_table"].camera
    for yaw in (0.0, 1.5, -3.0):
        d = table_edge_direction(_table_depth(yaw, noise_mm=8.0), cam)
        assert d is not None and abs(np.linalg.norm(d) - 1.0) < 1e-9
        got = _yaw_in_table_deg(d)
        assert abs(((got - yaw + 45.0) % 90.0) - 45.0) < 0.05, (yaw, got)  # edges: modulo 90 deg
    # A table top much larger than the view: its edges are the image's, not the table's.
    s = default_rig().sensors["oak_table"]
    huge = render_table_depth(cam, s.T_table_sensor.inverse(), table_size_mm=(5000.0, 5000.0), noise_mm=8.0)
    assert table_edge_direction(huge, cam) is None
    assert table_edge_direction(np.zeros((cam.height, cam.width), np.uint16), cam) is None


def test_edge_prior_holds_the_table_frame_yaw() -> None:
    rig = default_rig()
    devices, webcams = _split(rig)
    truth = rig.sensors["oak_table"].T_table_sensor
    errs = {}
    for use in (False, True):
        worst = 0.0
        for seed in (0, 1, 2):
            views = project_views(rig, noise_px=1.0, seed=seed, aim=aim_from_rig(rig))
            table = {"oak_table": _table_depth(0.0, noise_mm=8.0, seed=seed)}
            sol = solve_rig(views, spec=SPEC, device_cameras=devices, webcam_sizes=webcams, table_depth_mm=table,
                            use_table_edges=use)
            d = sol.bundle.T_table_sensor["oak_table"].R @ truth.R.T @ np.array([1.0, 0.0, 0.0])
            worst = max(worst, abs(float(np.degrees(np.arctan2(d[1], d[0])))))
        errs[use] = worst
    # The anchor's 24 corners at 1.3 m hold the yaw to ~0.15 deg (sd); the edges, weighted like one
    # more aligned board (0.15 deg), about halve it.
    assert errs[True] < 0.6 * errs[False], errs
    assert errs[True] < 0.13, errs


def test_link_views_reach_the_overhead_unit_at_several_heights() -> None:
    rig = default_rig()
    obj = corner_points_mm(SPEC)
    plan = capture_plan(SPEC, child_eye_mm=rig.child_eye_mm, n_seat=30, aim=aim_from_rig(rig))
    links = [p for p in plan if "overhead unit sees it" in p.instruction]
    assert len(links) == 15
    linked = 0
    for p in links:
        seen = set()
        for sid, s in rig.sensors.items():
            T_cb = s.T_table_sensor.inverse() @ p.T_table_board
            uv, ok = s.camera.project(T_cb.apply(obj))
            ok &= (uv[:, 0] >= 0) & (uv[:, 0] < s.camera.width) & (uv[:, 1] >= 0) & (uv[:, 1] < s.camera.height)
            centre = T_cb.apply(obj.mean(axis=0, keepdims=True))[0]
            facing = float(T_cb.R[:, 2] @ centre) / float(np.linalg.norm(centre))  # cos of the view's obliquity
            if ok.sum() >= 12 and facing > 0.35:
                seen.add(sid)
        linked += "oak_table" in seen and bool(seen & {"face_right", "face_centre", "face_left", "oak_child"})
    assert linked >= 0.8 * len(links), linked
    heights = [p.T_table_board.apply(obj.mean(axis=0, keepdims=True))[0, 2] for p in links]
    assert np.ptp(heights) > 150.0 and np.std(heights) > 50.0, heights


def test_edges_far_off_the_anchor_are_not_used() -> None:
    """A rim 10 deg off the anchor's axes is not the table the anchor was laid along: a note, no prior."""
    rig = default_rig()
    devices, webcams = _split(rig)
    views = project_views(rig, noise_px=1.0, seed=0, aim=aim_from_rig(rig))
    table = {"oak_table": _table_depth(10.0, noise_mm=8.0)}
    sol = solve_rig(views, spec=SPEC, device_cameras=devices, webcam_sizes=webcams, table_depth_mm=table)
    plain = solve_rig(views, spec=SPEC, device_cameras=devices, webcam_sizes=webcams, table_depth_mm=table,
                      use_table_edges=False)
    assert any("oak_table" in n and "not used" in n for n in sol.notes), sol.notes
    assert not plain.notes
    got, ref = sol.bundle.T_table_sensor["oak_table"], plain.bundle.T_table_sensor["oak_table"]
    assert np.allclose(got.R, ref.R, atol=1e-9) and np.allclose(got.t, ref.t, atol=1e-6)
