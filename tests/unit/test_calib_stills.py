"""Calibration stills: the depth units' views at 2x the stream, the stream's lens by scaling K."""

from __future__ import annotations

import numpy as np
import pytest

from gazetable.calibration.board import BoardSpec, corner_points_mm
from gazetable.calibration.detect import BoardView
from gazetable.calibration.errors import CalibrationError
from gazetable.calibration.plan import aim_from_rig, capture_plan
from gazetable.calibration.solve import pose_errors, rig_from_solution, solve_rig
from gazetable.calibration.stills import (camera_at_size, cameras_for_views, rescale_view, still_size,
                                          view_sizes)
from gazetable.core.camera import CameraModel
from gazetable.core.rig import Rig, default_rig
from gazetable.drivers.twin.board import render_table_depth

SPEC = BoardSpec()
LENS = CameraModel(640, 400, 441.0, 440.0, 321.2, 198.7, (-0.05, 0.02, 0.001, -0.0005, 0.0))


def test_still_lens_is_the_stream_lens_scaled() -> None:
    still = camera_at_size(LENS, still_size((640, 400)), sensor_id="oak_table")
    assert (still.width, still.height) == (1280, 800)
    assert still.dist == LENS.dist  # distortion acts on normalised coordinates: kept
    assert still.fx == pytest.approx(2 * LENS.fx) and still.fy == pytest.approx(2 * LENS.fy)
    # The same ray lands on the same spot of the image: pixel centres map as (u + 0.5) * 2 - 0.5.
    pts = np.random.default_rng(0).uniform([-400, -300, 800], [400, 300, 1500], size=(50, 3))
    uv1, _ = LENS.project(pts)
    uv2, _ = still.project(pts)
    np.testing.assert_allclose(uv2, (uv1 + 0.5) * 2.0 - 0.5, atol=1e-9)
    back = camera_at_size(still, (640, 400), sensor_id="oak_table")
    np.testing.assert_allclose(back.K, LENS.K, atol=1e-12)
    assert camera_at_size(LENS, (1920, 1200), sensor_id="oak_table").fx == pytest.approx(3 * LENS.fx)


@pytest.mark.parametrize("size", [(4056, 3040), (1280, 720), (648, 400)])
def test_a_still_of_another_aspect_is_refused_naming_the_sensor(size: tuple[int, int]) -> None:
    with pytest.raises(CalibrationError) as e:
        camera_at_size(LENS, size, sensor_id="oak_child")
    assert e.value.sensor == "oak_child" and "aspect" in e.value.what and f"{size[0]}x{size[1]}" in e.value.what
    assert "1280x800" in e.value.todo


def test_views_of_one_sensor_at_two_sizes_are_refused() -> None:
    ids = np.arange(6)
    uv = np.random.default_rng(1).uniform(0, 300, size=(6, 2))
    a = BoardView("oak_table", "table", ids, uv, (640, 400))
    b = rescale_view(a, (1280, 800))
    np.testing.assert_allclose(rescale_view(b, (640, 400)).corners_px, uv, atol=1e-12)
    assert view_sizes([b, BoardView("face_left", "seat_00", ids, uv, (1280, 720))]) == \
        {"oak_table": (1280, 800), "face_left": (1280, 720)}
    assert cameras_for_views({"oak_table": LENS}, [b])["oak_table"].width == 1280
    with pytest.raises(CalibrationError) as e:
        view_sizes([a, BoardView("oak_table", "seat_01", ids, uv * 2, (1280, 800))])
    assert e.value.sensor == "oak_table" and "640x400" in e.value.what and "1280x800" in e.value.what


def _project(rig: Rig, *, noise_px: float, scale: float, seed: int = 0) -> list[BoardView]:
    """A perfect detector's corners + noise; the depth units' views at ``scale`` x the stream."""
    rng = np.random.default_rng(seed)
    obj = corner_points_mm(SPEC)
    views = []
    for pl in capture_plan(SPEC, child_eye_mm=rig.child_eye_mm, n_seat=16, n_table=3, seed=seed,
                           aim=aim_from_rig(rig)):
        for sid, s in rig.sensors.items():
            cam = camera_at_size(s.camera, still_size((s.camera.width, s.camera.height), scale=scale),
                                 sensor_id=sid) if s.has_depth else s.camera
            T_cb = s.T_table_sensor.inverse() @ pl.T_table_board
            if T_cb.R[:, 2] @ T_cb.t <= 0 or abs(T_cb.R[2, 2]) < 0.35:
                continue
            uv, ok = cam.project(T_cb.apply(obj))
            ok &= (uv[:, 0] > 2) & (uv[:, 0] < cam.width - 3) & (uv[:, 1] > 2) & (uv[:, 1] < cam.height - 3)
            if ok.sum() < 8:
                continue
            ids = np.flatnonzero(ok)
            views.append(BoardView(sid, pl.view_id, ids, uv[ids] + rng.normal(0, noise_px, (ids.size, 2)),
                                   (cam.width, cam.height), 100.0))
    return views


def test_solve_on_stills_stores_the_stream_lens() -> None:
    rig = default_rig()
    views = _project(rig, noise_px=0.5, scale=2.0)
    assert view_sizes(views)["oak_table"] == (1280, 800) and view_sizes(views)["face_left"] == (1280, 720)
    devices = cameras_for_views({sid: s.camera for sid, s in rig.sensors.items() if s.has_depth}, views)
    webcams = {sid: (s.camera.width, s.camera.height) for sid, s in rig.sensors.items() if not s.has_depth}
    s = rig.sensors["oak_table"]
    # The depth stays at the stream's size (aligned to the 640x400 colour stream).
    table = {"oak_table": render_table_depth(s.camera, s.T_table_sensor.inverse(), table_size_mm=rig.table_size_mm,
                                             noise_mm=5.0)}
    sol = solve_rig(views, spec=SPEC, device_cameras=devices, webcam_sizes=webcams, table_depth_mm=table)
    assert sol.bundle.cameras["oak_table"].width == 1280
    for sid, (pos_mm, rot_deg) in pose_errors(sol.bundle.T_table_sensor,
                                              {k: v.T_table_sensor for k, v in rig.sensors.items()}).items():
        assert pos_mm < 6.0 and rot_deg < 0.8, (sid, pos_mm, rot_deg)
    out = rig_from_solution(rig, sol, date="2026-12-14")
    for sid in ("oak_table", "oak_child"):
        cam = out.sensors[sid].camera
        assert (cam.width, cam.height) == (640, 400)
        np.testing.assert_allclose(cam.K, rig.sensors[sid].camera.K, atol=1e-9)  # the stored lens, not refined
        # RMS in the stream's pixels: half the still's.
        assert out.sensors[sid].rms_px == pytest.approx(sol.bundle.rms_after_px[sid] / 2.0, abs=1e-4)
    assert out.sensors["face_left"].camera.width == 1280


def test_oak_still_output_needs_the_stream_aspect_and_an_open_device() -> None:
    from gazetable.drivers.base import DeviceError
    from gazetable.drivers.oak import OakDevice

    oak = OakDevice(None, sensor_id="oak_table", role="table_depth", width=640, height=400)
    with pytest.raises(ValueError, match="aspect"):
        oak.enable_stills(4056, 3040)  # the IMX378's full 4:3 frame is another crop: another lens
    oak.enable_stills(1280, 800)
    with pytest.raises(DeviceError, match="no still output"):
        oak.capture_still(0.1)  # not opened: no still queue (the hardware path is not run here)
