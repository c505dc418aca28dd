"""`gazetable record` (raw video only by this command) and `gazetable replay` error paths."""

from __future__ import annotations

import json

from typer.testing import CliRunner

from gazetable.cli.compose import replay_config
from gazetable.cli.main import app
from gazetable.cli.record_cmd import record
from gazetable.drivers.replay import ReplayDevice
from gazetable.drivers.session_format import EndOfStream
from gazetable.service.config import Config


def test_record_from_a_device_config(five_sensor_session, tmp_path):
    cfg = replay_config(Config(data_dir=tmp_path / "data"), five_sensor_session, realtime=False)
    out = tmp_path / "rec"
    counts = record(cfg, out, seconds=30.0)  # ends early: the replayed device reaches its end
    assert counts == {s: 60 for s in ("face_right", "face_centre", "face_left", "oak_child", "oak_table")}
    manifest = json.loads((out / "manifest.json").read_text())
    assert manifest["complete"] and manifest["rig"]["version"] == 1
    assert {s["sensor_id"]: s["has_depth"] for s in manifest["streams"]}["oak_table"] is True
    dev = ReplayDevice(out, realtime=False)
    dev.open()
    n = 0
    try:
        while True:
            n += len(dev.read(1.0))
    except EndOfStream:
        pass
    finally:
        dev.close()
    assert n == 300
    assert not (tmp_path / "data").exists() or not any((tmp_path / "data").glob("*.avi"))


def test_record_refuses_existing_folder(five_sensor_session, tmp_path):
    cfg_file = tmp_path / "c.toml"
    cfg_file.write_text(f'[[devices]]\nkind = "replay"\nfile = "{five_sensor_session}"\nrealtime = false\n')
    r = CliRunner().invoke(app, ["record", "--config", str(cfg_file), "--out", str(five_sensor_session),
                                 "--seconds", "1"])
    assert r.exit_code == 2 and "not empty" in r.output


def test_replay_of_a_folder_that_is_not_a_session(tmp_path):
    r = CliRunner().invoke(app, ["replay", str(tmp_path)])
    assert r.exit_code == 2 and "not a session folder" in r.output and str(tmp_path) in r.output


def test_run_with_a_broken_config(tmp_path):
    bad = tmp_path / "c.toml"
    bad.write_text("[web]\nport = 0\n")
    r = CliRunner().invoke(app, ["run", "--config", str(bad)])
    assert r.exit_code == 2 and "web.port" in r.output and "(line 2)" in r.output
