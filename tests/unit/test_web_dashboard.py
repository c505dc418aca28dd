"""The dashboard with a real viser server on loopback: live state, scene updates, heatmap, replay."""

from __future__ import annotations


import numpy as np
import pytest

from gazetable.core.rig import default_rig
from gazetable.core.types import AttentionEstimate, FaceObservation, Frame, FrameSet, GazeRay, TableObject
from gazetable.service.stage import FrameContext
from gazetable.service.store import open_store
from gazetable.web.dashboard import Dashboard, DashboardStage, LiveState, live_frame
from gazetable.web.dashboard.scene import HEAT_BIN_MM, attention_rgb, cone_mesh
from gazetable.web.palette import FIXED, rgb
from gazetable.web.storeview import StoreView


@pytest.fixture(scope="module")
def dash():
    d = Dashboard(default_rig(), port=18990)
    yield d
    d.stop()


def _obj(oid: str, x: float) -> TableObject:
    return TableObject(oid, oid.upper(), (x, 0.0, 40.0), (80.0, 80.0, 80.0), (0.0, 0.0), 80.0, 0)


def test_port_is_read_from_viser(dash):
    assert dash.port >= 18990  # viser moves on when busy; we report what it bound


def test_live_frame_puts_head_in_table_frame():
    rig = default_rig()
    sid = "face_centre"
    img = np.full((720, 1280, 3), 200, np.uint8)
    face = FaceObservation(sid, 1, (0, 0, 10, 10), np.zeros((478, 2)), np.eye(3), np.array([0.0, 0.0, 600.0]), 0.9)
    ctx = FrameContext(FrameSet(1, 1, {sid: Frame(sid, 1, 1, img)}), rig, faces={sid: face}, selected_sensor=sid)
    fr = live_frame(ctx, with_thumbnail=True)
    T = rig.sensors[sid].T_table_sensor
    assert np.allclose(fr.head_mm, T.t + T.R[:, 2] * 600.0)
    assert np.allclose(fr.head_R, T.R)
    assert fr.thumbnail.shape == (135, 240, 3)
    assert live_frame(ctx, with_thumbnail=False).thumbnail is None


def test_dwell_counts_frames_and_skips_gaps():
    live = LiveState()
    rig = default_rig()
    for i, (t_ms, target) in enumerate([(0, "a"), (33, "a"), (66, "b"), (2000, "b"), (2033, "b")]):
        t = t_ms * 1_000_000
        ctx = FrameContext(FrameSet(i, t, {}), rig, attention=AttentionEstimate(t, {target: 1.0}, target, 1.0))
        live.update(live_frame(ctx, with_thumbnail=False))
    dwell = live.dwell()
    assert dwell["a"] == pytest.approx(0.033) and dwell["b"] == pytest.approx(0.033 + 0.033)


def test_objects_coloured_by_attention_and_removed(dash):
    scene = dash.scene
    objs = [_obj("car", 100.0).to_dict(), _obj("cup", -100.0).to_dict()]
    scene.update_objects(objs, {"car": 0.7, "cup": 0.3}, "car")
    colours = scene.colours()
    assert colours["car"] != colours["cup"]  # each object its own palette colour
    assert set(scene._objects) == {"car", "cup"}
    assert tuple(scene._objects["car"][0].color) == rgb(colours["car"])  # the target: full colour
    assert tuple(scene._objects["cup"][0].color) == attention_rgb(colours["cup"], 0.3)
    assert "30%" in scene._objects["cup"][1].text
    # only the target's label shows, so labels never overlap; a click pins another one
    assert scene._objects["car"][1].visible and not scene._objects["cup"][1].visible
    scene._toggle_pin("cup")
    scene.update_objects(objs, {"car": 0.7, "cup": 0.3}, "car")
    assert scene._objects["cup"][1].visible
    scene._toggle_pin("cup")
    scene.update_objects(objs[:1], {"car": 1.0}, "robot")
    assert set(scene._objects) == {"car"} and tuple(scene._targets["robot"].color) == rgb(FIXED["robot"])
    assert not scene._objects["car"][1].visible
    assert attention_rgb(colours["car"], 0.0) != attention_rgb(colours["car"], 1.0)


def test_heatmap_bins_table_hits(dash):
    scene = dash.scene
    scene.reset_heatmap()
    origins = np.array([[-650.0, 0.0, 300.0]] * 3 + [[-650.0, 0.0, 300.0]])
    # three rays to (0, 0, 0), one upward (no hit)
    dirs = np.array([[650.0, 0.0, -300.0]] * 3 + [[1.0, 0.0, 0.5]])
    scene.add_heat(origins, dirs / np.linalg.norm(dirs, axis=1, keepdims=True))
    i, j = np.nonzero(scene._heat)
    assert scene._heat.sum() == 3 and i.size == 1
    centre = scene._heat_origin_mm + (np.array([i[0], j[0]]) + 0.5) * HEAT_BIN_MM
    assert np.all(np.abs(centre) <= HEAT_BIN_MM)
    scene.push_heatmap()
    assert scene._heat_pc.visible and scene._heat_pc.points.shape == (1, 3)


def test_cone_mesh_is_closed_fan():
    v, f = cone_mesh(segments=8)
    assert v.shape == (9, 3) and f.shape == (8, 3) and f.max() == 8
    assert np.allclose(np.linalg.norm(v[1:, :2], axis=1), 1.0) and np.allclose(v[1:, 2], 1.0)


def test_stage_throttles_redraws(dash):
    """Every frame updates the live state; the scene is redrawn at most once per period."""
    rig = default_rig()
    stage = DashboardStage(dash)
    draws = []
    orig, period = dash.draw, dash.min_period_s
    dash.draw = lambda fr: (draws.append(fr.t_ns), orig(fr))  # count real draws
    dash.min_period_s = 3600.0  # no clock in the test: only the first frame may draw
    dash._last_draw = float("-inf")
    try:
        for n in range(30):
            t = 1_000_000_000 + n * 33_000_000
            ctx = FrameContext(FrameSet(n, t, {}), rig, objects=[_obj("car", 100.0)],
                               attention=AttentionEstimate(t, {"car": 1.0}, "car", 1.0),
                               gaze=GazeRay(t, (-650.0, 0.0, 300.0), (0.9, 0.0, -0.43), 0.9, "face_centre"))
            stage.process(ctx.frameset, ctx)
            if n == 19:
                dash._last_draw = float("-inf")  # as if the period had passed
        assert draws == [1_000_000_000, 1_000_000_000 + 20 * 33_000_000]
        assert dash.live.frame.t_ns == 1_000_000_000 + 29 * 33_000_000
        assert dash.live.snapshot()["map_target"] == "car"
    finally:
        dash.draw, dash.min_period_s = orig, period


def test_replay_scrubs_stored_session(dash, tmp_path):
    with open_store(tmp_path) as store:
        sid = store.start_session(child_code="RP1")
        t0 = 5_000_000_000
        for i in range(60):
            t = t0 + i * 50_000_000
            target = "car" if i < 30 else "robot"
            store.add_gaze(sid, GazeRay(t, (-650.0, 0.0, 300.0), (0.9, 0.0, -0.43), 0.9, "face_left"))
            store.add_attention(sid, AttentionEstimate(t, {target: 0.9}, target, 0.9))
        store.upsert_object(sid, _obj("car", 100.0))
        store.flush()
        dash.view = StoreView(store)
        try:
            assert dash.replay.load(sid) and dash.replaying
            assert dash.replay.state_at(0.5)["map_target"] == "car"
            st = dash.replay.state_at(2.0)
            assert st["map_target"] == "robot" and st["gaze_index"] == 40
            dash.replay.show(2.0)
            assert tuple(dash.scene._targets["robot"].color) == rgb(FIXED["robot"])
            assert dash.scene._heat.sum() == 41  # everything looked at up to t = 2 s
            assert not dash.replay.load(999)
            dash.replay.leave()
            assert not dash.replaying
        finally:
            dash.view = None


def test_no_thumbnail_unless_session_allows_video(dash):
    rig = default_rig()
    sid = "face_left"
    img = np.zeros((720, 1280, 3), np.uint8)
    ctx = FrameContext(FrameSet(1, 1, {sid: Frame(sid, 1, 1, img)}), rig, selected_sensor=sid)
    stage = DashboardStage(dash)
    dash.set_session(5, "V1", allow_video=False)
    stage.process(ctx.frameset, ctx)
    assert dash.live.frame.thumbnail is None and not dash._thumb.visible
    dash.set_session(6, "V2", allow_video=True)
    dash._last_thumb = float("-inf")
    stage.process(ctx.frameset, ctx)
    assert dash.live.frame.thumbnail is not None and dash._thumb.visible
    dash.set_session(None, None)


def test_rename_object_from_panel(dash, tmp_path):
    labels = []
    with open_store(tmp_path) as store:
        sid = store.start_session(child_code="LB1")
        dash.view, dash.controls.on_object_label = StoreView(store), lambda oid, lab: labels.append((oid, lab))
        try:
            dash.set_session(sid, "LB1")
            dash.draw(live_frame(FrameContext(FrameSet(1, 1, {}), default_rig(), objects=[_obj("car", 0.0)]),
                                 with_thumbnail=False))
            assert dash._obj_pick.options == ("car",)
            assert not dash.rename_object("cup", "blue cup")
            assert not dash.rename_object("car", "  ")
            assert dash.rename_object("car", "red car")
            store.flush()
            assert labels == [("car", "red car")]
            assert store.count("labels", sid) == 1
        finally:
            dash.view, dash.controls.on_object_label = None, None
            dash.set_session(None, None)


def test_a_session_the_daemon_started_shows_in_the_panels_and_labels_not_ids(dash):
    rig = default_rig()
    t = 1_000_000_000
    ctx = FrameContext(FrameSet(1, t, {}), rig, session_id=41, child_code="D1", objects=[_obj("obj2", 0.0)],
                       attention=AttentionEstimate(t, {"obj2": 0.9}, "obj2", 0.9))
    DashboardStage(dash).process(ctx.frameset, ctx)
    try:
        assert "Session **41** for child **D1** running" in dash._session_md.content
        dash.draw(dash.live.frame)
        assert "Looking at: **OBJ2**" in dash._tracking_md.content  # the label, not the id
        panel = dash.live.snapshot()["panel"]
        assert (panel["target"], panel["label"], panel["colour"]) == ("obj2", "OBJ2", dash.scene.colours()["obj2"])
    finally:
        dash.set_session(None, None)
