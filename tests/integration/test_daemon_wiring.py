"""The composition root's wiring: config -> driver objects; a missing camera is a state, not a crash."""

from __future__ import annotations

from pathlib import Path

from gazetable.cli.compose import build_devices, make_daemon, sensor_ids_for
from gazetable.core.rig import default_rig
from gazetable.drivers.oak import OakDevice
from gazetable.drivers.replay import ReplayDevice
from gazetable.drivers.twin.device import TwinDevice
from gazetable.drivers.webcam import WebcamDevice
from gazetable.service.config import Config, load_config
from gazetable.service.store import open_store

ROOT = Path(__file__).resolve().parents[2]


def test_default_config_builds_the_twin():
    rig = default_rig()
    (dev,) = build_devices(Config(), rig=rig)
    assert isinstance(dev, TwinDevice) and dev.loop and dev.sensor_ids == list(rig.sensors)


def test_example_config_builds_real_drivers(tmp_path):
    text = (ROOT / "deploy" / "example-config.toml").read_text().replace('rig = "/etc/gazetable/rig.toml"', "")
    p = tmp_path / "c.toml"
    p.write_text(text)
    cfg = load_config(p)
    rig = cfg.load_rig()
    devs = build_devices(cfg, rig=rig)  # constructing touches no hardware; capture threads open them
    assert [type(d) for d in devs] == [WebcamDevice] * 3 + [OakDevice] * 2
    assert [d.device_id for d in devs] == ["cam_right", "cam_centre", "cam_left", "oak1", "oak2"]
    assert sensor_ids_for(cfg, devs, rig) == ["face_right", "face_centre", "face_left", "oak_child", "oak_table"]


def test_missing_webcam_is_health_not_a_crash(five_sensor_session, tmp_path):
    missing = "/dev/v4l/by-id/usb-not-plugged-in-video-index0"
    p = tmp_path / "c.toml"
    p.write_text(f"""
data_dir = "data"
[[devices]]
kind = "webcam"
name = "cam_right"
path = "{missing}"
[[devices.streams]]
sensor_id = "face_right"
role = "face_cam"
width = 1280
height = 720
fps = 30

[[devices]]
kind = "replay"
file = "{five_sensor_session}"
loop = true
streams = [
  {{sensor_id = "face_centre", role = "face_cam", width = 1280, height = 720, fps = 30}},
  {{sensor_id = "face_left", role = "face_cam", width = 1280, height = 720, fps = 30}},
  {{sensor_id = "oak_child", role = "child_depth", width = 640, height = 400, fps = 30}},
  {{sensor_id = "oak_table", role = "table_depth", width = 640, height = 400, fps = 30}},
]
""")
    cfg = load_config(p)
    daemon = make_daemon(cfg)
    assert isinstance(daemon.devices[1], ReplayDevice)
    assert daemon.run(duration_s=3.0) == 0
    status = daemon.status()
    assert daemon.framesets >= 30
    assert sorted(status["health"]) == ["face_centre", "face_left", "face_right", "oak_child", "oak_table"]
    cam = status["health"]["face_right"]
    assert cam["state"] == "lost" and missing in cam["message"]
    assert status["health"]["face_centre"]["state"] in ("ok", "degraded")
    assert status["sync"]["sensors"]["face_right"]["used"] == 0
    assert status["sync"]["sensors"]["face_centre"]["used"] > 0
    with open_store(tmp_path / "data", readonly=True) as store:
        assert store.list_sessions()[0]["state"] == "finished"


def test_full_pipeline_wiring_runs_without_stage_errors(five_sensor_session, tmp_path, data_dir):
    import pytest

    from gazetable.cli.compose import analysis_stages
    from gazetable.core.models import ModelError, model_path, verify_model
    from gazetable.service.attention import EventInbox

    try:
        verify_model(model_path(data_dir=data_dir))
    except ModelError as exc:
        pytest.skip(f"face model not fetched: {exc}")
    cfg = Config(data_dir=data_dir)
    from gazetable.cli.compose import replay_config

    cfg = replay_config(cfg, five_sensor_session, realtime=False, loop=False)
    store = open_store(data_dir)
    stages = analysis_stages(cfg, rig=cfg.load_rig(), store=store, inbox=EventInbox())
    daemon = make_daemon(cfg, store=store, before=stages)
    assert daemon.run(duration_s=60.0) == 0
    st = daemon.status()["stages"]
    assert list(st)[-1] == "store" and len(st) == 10, list(st)
    assert {k: v["errors"] for k, v in st.items()} == {k: 0 for k in st}, {k: v["last_error"] for k, v in st.items()}
    # As-fast-as-possible replay outruns the face model, so the synchronizer skips ticks (counted).
    # The perception thread's stages ran on every FrameSet it took, the analysis thread's on every
    # context not replaced in the handoff between them (counted too).
    # The mapping thread's stages ran on every context offered to it and not replaced by a newer one.
    perception, mapping = ("face", "selector"), ("objects", "map", "saliency", "map_labels")
    assert all(v["calls"] == daemon.perceived for k, v in st.items() if k in perception)
    assert all(v["calls"] == daemon.framesets for k, v in st.items() if k not in perception + mapping)
    slot = daemon.status()["mapping_slot"]
    assert slot["put"] == daemon.framesets and slot["pending"] == 0
    assert all(v["calls"] == slot["put"] - slot["replaced"] >= 1 for k, v in st.items() if k in mapping)
    assert daemon.perceived == daemon.framesets + daemon.status()["handoff"]["replaced"] and daemon.framesets >= 10
