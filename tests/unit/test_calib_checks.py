"""Depth-plane check, verification verdicts, the top view, targets and the resumable state."""

from __future__ import annotations

import json

import numpy as np
import pytest

from gazetable.calibration.board import BoardSpec
from gazetable.calibration.bundle import BundleResult
from gazetable.calibration.verify import depth_plane_error
from gazetable.calibration.detect import BoardView
from gazetable.calibration.errors import CalibrationError
from gazetable.calibration.plan import capture_plan
from gazetable.calibration.state import STATE_FILE, WizardState
from gazetable.calibration.verify import plot_top_view, verify
from gazetable.core.rig import default_rig
from gazetable.drivers.twin.board import render_board_depth

SPEC = BoardSpec()


def _anchor_view():
    rig = default_rig()
    s = rig.sensors["oak_table"]
    T_cb = s.T_table_sensor.inverse() @ capture_plan(SPEC, child_eye_mm=rig.child_eye_mm)[0].T_table_board
    from gazetable.calibration.board import corner_points_mm
    uv, _ = s.camera.project(T_cb.apply(corner_points_mm(SPEC)))
    v = BoardView("oak_table", "table", np.arange(SPEC.n_corners), uv, (s.camera.width, s.camera.height), 100.0)
    return s, T_cb, v


def test_depth_plane_error_measures_an_offset() -> None:
    s, T_cb, v = _anchor_view()
    d = render_board_depth(s.camera, T_cb, size_mm=(SPEC.width_mm, SPEC.height_mm), noise_mm=2.0)
    ok = depth_plane_error(d, v, s.camera, T_cb)
    assert abs(ok.median_mm) < 1.0 and ok.rms_mm < 4.0 and ok.valid_fraction > 0.9
    shifted = np.where(d > 0, d + 20, 0).astype(np.uint16)
    # 20 mm more depth along the view ray is ~20 mm * cos(tilt) behind the plane.
    assert 15.0 < depth_plane_error(shifted, v, s.camera, T_cb).median_mm < 21.0


def test_no_valid_depth_on_the_board_says_what_to_do() -> None:
    s, T_cb, v = _anchor_view()
    with pytest.raises(CalibrationError, match="valid depth") as e:
        depth_plane_error(np.zeros((s.camera.height, s.camera.width), np.uint16), v, s.camera, T_cb)
    assert "range" in e.value.todo and e.value.sensor == "oak_table"
    with pytest.raises(CalibrationError, match="does not match"):
        depth_plane_error(np.zeros((10, 10), np.uint16), v, s.camera, T_cb)


def test_verdicts_and_top_view(tmp_path) -> None:
    rig = default_rig()
    s, T_cb, v = _anchor_view()
    poses = {sid: x.T_table_sensor for sid, x in rig.sensors.items()}
    cams = {sid: x.camera for sid, x in rig.sensors.items()}
    good = BundleResult(poses, {}, cams, {k: 0.3 for k in poses}, {k: 0.3 for k in poses}, {k: 0 for k in poses})
    checks = {c.sensor_id: c for c in verify([v], good, SPEC)}
    assert checks["oak_table"].verdict == "warn" and "shares no view" in checks["oak_table"].reasons[0]
    bad = BundleResult(poses, {}, cams, {k: 3.0 for k in poses}, {k: 3.0 for k in poses}, {k: 0 for k in poses})
    c = {c.sensor_id: c for c in verify([v], bad, SPEC)}["oak_table"]
    assert c.verdict == "fail" and any("RMS" in r for r in c.reasons) and c.todo
    png = plot_top_view(rig, tmp_path / "top.png")
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_state_resumes_and_refuses_damage(tmp_path) -> None:
    st = WizardState.open(tmp_path)
    _, _, v = _anchor_view()
    st.add_views([v])
    st.mark("intrinsics", {"face_centre": {"fx": 900.0}})
    again = WizardState.open(tmp_path)
    assert again.is_done("intrinsics") and not again.is_done("extrinsics")
    assert again.views[0].n == v.n and np.allclose(again.views[0].corners_px, v.corners_px)
    again.forget("intrinsics")
    assert not WizardState.open(tmp_path).is_done("intrinsics")
    with pytest.raises(CalibrationError, match="started with board"):
        WizardState.open(tmp_path, board=BoardSpec(squares_x=6))
    (tmp_path / STATE_FILE).write_text(json.dumps({"format": "other"}))
    with pytest.raises(CalibrationError, match="format"):
        WizardState.open(tmp_path)
    (tmp_path / STATE_FILE).write_text("{not json")
    with pytest.raises(CalibrationError, match="unreadable"):
        WizardState.open(tmp_path)
