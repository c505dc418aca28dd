"""The twin's board renderer against the detector: ids and sub-pixel corners agree with truth."""

from __future__ import annotations

import numpy as np
import pytest

from gazetable.calibration.board import BoardSpec, corner_points_mm
from gazetable.calibration.detect import BoardDetector
from gazetable.calibration.plan import capture_plan, seat_pose
from gazetable.core.rig import default_rig
from gazetable.drivers.twin.board import BoardTexture, render_board, render_board_depth

SPEC = BoardSpec()


@pytest.fixture(scope="module")
def tex() -> BoardTexture:
    return BoardTexture.charuco(squares_x=SPEC.squares_x, squares_y=SPEC.squares_y, square_mm=SPEC.square_mm,
                                marker_mm=SPEC.marker_mm, dictionary=SPEC.dictionary)


@pytest.mark.parametrize("sensor", ["face_centre", "face_left", "oak_child"])
def test_detected_corners_match_truth(tex: BoardTexture, sensor: str) -> None:
    rig = default_rig()
    s = rig.sensors[sensor]
    T = seat_pose(SPEC, centre_mm=rig.child_eye_mm + [200, 0, -110], tilt_back_deg=20, yaw_deg=10, roll_deg=5)
    T_cb = s.T_table_sensor.inverse() @ T
    img, uv, vis = render_board(tex, s.camera, T_cb, corners_mm=corner_points_mm(SPEC), blur_sigma_px=0.5,
                                noise_sigma=2.0)
    v = BoardDetector(SPEC).detect(img, sensor_id=sensor, view_id="seat")
    assert v is not None and v.n >= 12
    assert vis[v.ids].all()
    err = np.linalg.norm(v.corners_px - uv[v.ids], axis=1)
    assert np.median(err) < 0.15  # no +0.5 px bias, sub-pixel accurate
    assert np.max(err) < 2.0  # a corner near the image edge may drift; the robust loss absorbs it


def test_blur_lowers_sharpness_and_empty_view_is_none(tex: BoardTexture) -> None:
    rig = default_rig()
    s = rig.sensors["face_centre"]
    T_cb = s.T_table_sensor.inverse() @ seat_pose(SPEC, centre_mm=rig.child_eye_mm + [200, 0, -110],
                                                  tilt_back_deg=10, yaw_deg=0)
    det = BoardDetector(SPEC)
    sharp = det.detect(render_board(tex, s.camera, T_cb, blur_sigma_px=0.4)[0], sensor_id="a", view_id="1")
    soft = det.detect(render_board(tex, s.camera, T_cb, blur_sigma_px=2.5)[0], sensor_id="a", view_id="2")
    assert sharp is not None and soft is not None and soft.sharpness < 0.5 * sharp.sharpness
    # The flat anchor on the table is out of the face camera's view: no board, not an exception.
    anchor = capture_plan(SPEC, child_eye_mm=rig.child_eye_mm)[0]
    img, _, vis = render_board(tex, s.camera, s.T_table_sensor.inverse() @ anchor.T_table_board,
                               corners_mm=corner_points_mm(SPEC))
    assert not vis.any() and det.detect(img, sensor_id="a", view_id="table") is None


def test_depth_render_is_the_board_plane(tex: BoardTexture) -> None:
    rig = default_rig()
    s = rig.sensors["oak_table"]
    T_cb = s.T_table_sensor.inverse() @ capture_plan(SPEC, child_eye_mm=rig.child_eye_mm)[0].T_table_board
    d = render_board_depth(s.camera, T_cb, size_mm=(SPEC.width_mm, SPEC.height_mm))
    assert d.dtype == np.uint16 and (d > 0).sum() > 1000
    # The anchor lies on the table (z = 0), the camera is 1300 mm above it, pitched slightly.
    assert 1250 < np.median(d[d > 0]) < 1350


def test_subpix_window_stays_inside_the_marker_margin() -> None:
    # A view foreshortened 4:1 vertically: squares 80 px wide, 20 px high. The window must follow
    # the short side (the white margin around a marker is 1/8 of a square), not the median side.
    from gazetable.calibration.detect import _subpix_windows

    nx = SPEC.squares_x - 1
    ids = np.arange(nx * (SPEC.squares_y - 1))
    uv = np.stack([80.0 * (ids % nx), 20.0 * (ids // nx)], axis=1) + 100.0
    win = _subpix_windows(ids, uv, nx)
    assert win.shape == ids.shape and win.max() <= 20 / 8 and win.min() >= 2
    big = _subpix_windows(ids, uv * 4.0, nx)  # a close board: larger windows, still clipped
    assert (big == 8).all()


def test_tilted_view_corners_stay_sub_pixel(tex: BoardTexture) -> None:
    # Tilted back 50 deg: with one window size per view corners drifted up to 3 px toward the markers.
    rig = default_rig()
    s = rig.sensors["face_left"]
    T = seat_pose(SPEC, centre_mm=rig.child_eye_mm + [200, 0, -110], tilt_back_deg=50, yaw_deg=0, roll_deg=5)
    img, uv, _ = render_board(tex, s.camera, s.T_table_sensor.inverse() @ T, corners_mm=corner_points_mm(SPEC),
                              blur_sigma_px=0.5, noise_sigma=2.0)
    v = BoardDetector(SPEC).detect(img, sensor_id="face_left", view_id="tilted")
    assert v is not None and v.n >= 12
    err = np.linalg.norm(v.corners_px - uv[v.ids], axis=1)
    assert np.median(err) < 0.1 and np.percentile(err, 90) < 1.0, err
