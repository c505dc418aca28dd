"""The renderer against its own truth: pupils, id buffers, depth, LED, absence of the face."""

from __future__ import annotations

import json

import numpy as np
import pytest

from gazetable.core.rig import default_rig
from gazetable.drivers.twin import ids
from gazetable.drivers.twin.world import TwinWorld

RIG = default_rig()


@pytest.fixture(scope="module")
def demo() -> TwinWorld:
    w = TwinWorld("demo", rig=RIG, seed=2)
    yield w
    w.close()


def _expected_pupil_area_px(truth: dict, sensor_id: str, eye: str) -> float:
    spec = RIG.sensor(sensor_id)
    e = truth["eyes"][eye]
    p = np.array(e["pupil_centre_mm"])
    cam_pos = spec.T_table_sensor.t
    view = (cam_pos - p) / np.linalg.norm(cam_pos - p)
    z = spec.T_table_sensor.inverse().apply(p)[2]
    r_px = e["pupil_radius_mm"] * spec.camera.fx / z
    return float(np.pi * r_px ** 2 * max(np.dot(view, e["optical_axis"]), 0.0))


@pytest.mark.parametrize("scenario,seed,times", [("gaze_eval", 0, [5.5, 11.5]), ("yaw_sweep", 1, [0.5, 3.5, 6.5]),
                                                 ("cue_reactive", 4, [1.0])])
def test_pupil_projection_matches_rendered_pupil(scenario: str, seed: int, times: list[float]) -> None:
    w = TwinWorld(scenario, rig=RIG, seed=seed, sensor_ids=["face_right", "face_centre", "face_left", "oak_child"])
    checked = 0
    try:
        for t in times:
            for r in w.render(t):
                tr = r.truth
                for eye in ("left", "right"):
                    n = tr["camera"]["pupil_pixels"][eye]
                    if n < 12 or n < 0.85 * _expected_pupil_area_px(tr, r.sensor_id, eye):
                        continue  # hidden by lid/nose or too small to centroid
                    vs, us = np.nonzero(tr["id_buffer"] == ids.PUPIL[eye])
                    err = np.hypot(us.mean() - tr["camera"]["pupil_px"][eye][0], vs.mean() - tr["camera"]["pupil_px"][eye][1])
                    assert err < 0.5, (scenario, t, r.sensor_id, eye, err)
                    checked += 1
    finally:
        w.close()
    assert checked >= 4 * len(times)


def test_truth_is_json_and_names_visible_things(demo: TwinWorld) -> None:
    rs = demo.render(3.0)
    assert [r.sensor_id for r in rs] == list(RIG.sensors)
    for r in rs:
        tr = dict(r.truth)
        idb = tr.pop("id_buffer")
        assert idb.dtype == np.uint16 and idb.shape == r.image.shape[:2]
        assert np.all(idb != ids.NONE)  # the room encloses every view (only depth is cleared)
        json.dumps(tr)
        assert tr["looked_at"] == "robot" and tr["present"]
        assert tr["sensor_id"] == r.sensor_id
        if r.sensor_id.startswith("face"):
            assert tr["camera"]["face_visible"]
            assert np.count_nonzero(idb == ids.SKIN) > 5000
    table = next(r for r in rs if r.sensor_id == "oak_table").truth["id_buffer"]
    present = set(np.unique(table).tolist())
    assert {ids.TABLE, ids.ROBOT, ids.OBJECT_BASE, ids.OBJECT_BASE + 1, ids.OBJECT_BASE + 2} <= present
    # the occluded block is hidden from the child's eyes but visible from above
    assert ids.OBJECT_BASE + 3 in present


def test_child_away_renders_no_face(demo: TwinWorld) -> None:
    for r in demo.render(45.0):
        assert not r.truth["present"] and not r.truth["camera"]["face_visible"]
        assert r.truth["looked_at"] == "elsewhere" and r.truth["gaze"] is None
        assert not np.isin(r.truth["id_buffer"], ids.FACE_IDS).any()


def test_depth_is_metric_noisy_and_drops_edges(demo: TwinWorld) -> None:
    r = next(r for r in demo.render(3.0) if r.sensor_id == "oak_table")
    d = r.depth_mm
    assert d.dtype == np.uint16 and d.shape == (400, 640)
    spec = RIG.sensor("oak_table")
    idb = r.truth["id_buffer"]
    vs, us = np.nonzero((idb == ids.TABLE) & (d > 0))
    rays = spec.camera.pixel_rays(np.stack([us, vs], 1).astype(float))
    R, t = spec.T_table_sensor.R, spec.T_table_sensor.t
    dirs = rays @ R.T
    s = -t[2] / dirs[:, 2]  # ray length to the table plane z = 0
    z_true = s * rays[:, 2]
    err = d[vs, us].astype(float) - z_true
    assert abs(float(np.median(err))) < 2.0
    assert 0.3 < float(np.std(err)) < 10.0
    # pixels next to an object's outline are dropped more often than the table average
    obj = np.isin(idb, [ids.OBJECT_BASE, ids.OBJECT_BASE + 1, ids.OBJECT_BASE + 2])
    import cv2
    ring = cv2.dilate(obj.astype(np.uint8), np.ones((3, 3), np.uint8)).astype(bool) & ~obj
    assert (d[ring] == 0).mean() > 5 * (d[idb == ids.TABLE] == 0).mean()


def test_led_follows_schedule(demo: TwinWorld) -> None:
    on = [r for r in demo.render(1.05) if r.sensor_id == "face_centre"][0]
    off = [r for r in demo.render(1.5) if r.sensor_id == "face_centre"][0]
    assert on.truth["led_on"] and not off.truth["led_on"]
    px_on = on.image[on.truth["id_buffer"] == ids.LED]
    px_off = off.image[off.truth["id_buffer"] == ids.LED]
    assert len(px_on) > 10 and px_on[:, 2].mean() > px_off[:, 2].mean() + 80
    assert on.latency_ns > 0


def test_textured_board_at_a_pose(demo: TwinWorld) -> None:
    from gazetable.core.geometry import Pose
    squares = (np.indices((8, 12)).sum(axis=0) % 2).astype(np.uint8) * 255
    rgb = np.repeat(np.kron(squares, np.ones((40, 40), np.uint8))[:, :, None], 3, axis=2)
    m = demo.moment(3.0)
    # face up, flat on the table (z out of the face = table up), corner at (-300, -200)
    m.state.board = (Pose(np.diag([1.0, 1.0, 1.0]), np.array([-300.0, -200.0, 1.0])), rgb, (360.0, 240.0))
    img, idb, _ = demo.renderer.render(m.state, "oak_table")
    on = idb == ids.BOARD
    assert on.sum() > 2000
    grey = img[on].mean(axis=1)
    assert (grey < 60).mean() > 0.25 and (grey > 120).mean() > 0.25  # both square colours show


def test_face_turned_away_is_not_visible() -> None:
    w = TwinWorld("yaw_sweep", rig=RIG, seed=0, sensor_ids=["face_right", "face_left"])
    try:
        right, left = w.render(7.0)  # head yaw 60 toward the child's left: face_right sees its side
    finally:
        w.close()
    assert right.truth["camera"]["facing_deg"] > 90 and not right.truth["camera"]["face_visible"]
    assert right.truth["camera"]["pupil_pixels"] == {"left": 0, "right": 0}
    assert left.truth["camera"]["facing_deg"] < 30 and left.truth["camera"]["face_visible"]
