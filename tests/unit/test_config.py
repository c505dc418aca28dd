"""The config: pydantic models, TOML line numbers in errors, the twin default, `config check`."""

from __future__ import annotations

from pathlib import Path

import pytest
from pydantic import BaseModel
from typer.testing import CliRunner

from gazetable.core.rig import default_rig, save_rig
from gazetable.service.config import Config, ConfigError, check_config, load_config

ROOT = Path(__file__).resolve().parents[2]
EXAMPLE = ROOT / "deploy" / "example-config.toml"


def _walk(model: type[BaseModel], seen: set[type]) -> list[str]:
    missing = []
    seen.add(model)
    assert model.model_config.get("extra") == "forbid", model.__name__
    for name, f in model.model_fields.items():
        if not f.description:
            missing.append(f"{model.__name__}.{name}")
        for tp in getattr(f.annotation, "__args__", ()) + (f.annotation,):
            if isinstance(tp, type) and issubclass(tp, BaseModel) and tp not in seen:
                missing += _walk(tp, seen)
    return missing


def test_every_field_described_and_strict():
    assert _walk(Config, set()) == []


def test_default_is_the_twin_on_the_default_rig(monkeypatch, tmp_path):
    monkeypatch.setenv("GAZETABLE_DATA_DIR", str(tmp_path))
    cfg = load_config(None)
    assert [d.kind for d in cfg.devices] == ["twin"]
    assert cfg.data_dir == tmp_path and cfg.rig is None
    assert cfg.zenoh.listen == ["tcp/127.0.0.1:7447"] and cfg.zenoh.multicast_scouting is False
    assert cfg.web.host == "127.0.0.1" and cfg.session.allow_video is False
    assert set(cfg.load_rig().sensors) == {"face_right", "face_centre", "face_left", "oak_child", "oak_table"}


def _example_with_rig(tmp_path: Path) -> Path:
    save_rig(default_rig(), tmp_path / "rig.toml")
    text = EXAMPLE.read_text().replace('rig = "/etc/gazetable/rig.toml"', 'rig = "rig.toml"')
    text = text.replace('data_dir = "/var/lib/gazetable"', 'data_dir = "data"')
    p = tmp_path / "config.toml"
    p.write_text(text)
    return p


def test_example_config_is_valid(tmp_path):
    p = _example_with_rig(tmp_path)
    assert check_config(p) == []
    cfg = load_config(p)
    assert cfg.rig == tmp_path / "rig.toml" and cfg.data_dir == tmp_path / "data"  # relative to the file
    assert [d.kind for d in cfg.devices] == ["webcam"] * 3 + ["oak"] * 2
    assert cfg.devices[3].mxid == "14442C10D13EABCE00"
    assert cfg.sensor_ids() == ["face_right", "face_centre", "face_left", "oak_child", "oak_table"]


BAD = """\
table_id = "t1"
colour = "blue"

[[devices]]
kind = "webcam"
path = "/dev/video0"
[[devices.streams]]
sensor_id = "face_left"
role = "face_cam"
width = 1280
height = 720
fps = -1

[[devices]]
kind = "oak"
[[devices.streams]]
sensor_id = "oak_child"
role = "child_depht"
width = 640
height = 400
fps = 30

[web]
port = 99999
"""


def test_every_error_with_path_and_line(tmp_path):
    p = tmp_path / "bad.toml"
    p.write_text(BAD)
    errors = check_config(p)
    assert len(errors) == 4, errors
    joined = "\n".join(errors)
    assert "colour: Extra inputs are not permitted (line 2)" in joined
    assert "devices[0].streams[0].fps: Input should be greater than 0 (line 12)" in joined
    assert "devices[1].streams[0].role:" in joined and "(line 18)" in joined
    assert "web.port:" in joined and "(line 24)" in joined
    with pytest.raises(ConfigError) as ei:
        load_config(p)
    assert ei.value.errors == errors and str(p) in str(ei.value)


@pytest.mark.parametrize("text,needle", [
    ('[[devices]]\nkind = "oak"\n[[devices.streams]]\nsensor_id = "x"\nrole = "child_depth"\n'
     'width = 1\nheight = 1\nfps = 1\n', "devices[0]: a oak device needs `mxid` (line 1)"),
    ('[[devices]]\nkind = "replay"\n', "needs `file`"),
    ('[[devices]]\nkind = "webcam"\npath = "0"\n', "at least one entry in `streams`"),
    ('[zenoh]\nmode = "client"\n', "client mode needs at least one `connect`"),
    ('[zenoh]\nlisten = ["127.0.0.1:7447"]\n', "not of the form proto/address:port"),
    ('devices = []\n', "devices: List should have at least 1 item"),
    ('[session]\nchild_code = "Anna Smith"\n', "session.child_code"),
    ('table_id = \n', "not valid TOML"),
])
def test_specific_errors(tmp_path, text, needle):
    p = tmp_path / "c.toml"
    p.write_text(text)
    errors = check_config(p)
    assert any(needle in e for e in errors), errors


def test_duplicate_sensor_and_rig_mismatch(tmp_path):
    stream = 'sensor_id = "{}"\nrole = "face_cam"\nwidth = 640\nheight = 480\nfps = 30\n'
    dev = '[[devices]]\nkind = "webcam"\npath = "/dev/video{}"\n[[devices.streams]]\n'
    p = tmp_path / "c.toml"
    p.write_text(dev.format(0) + stream.format("face_left") + dev.format(1) + stream.format("face_left"))
    assert any("configured twice" in e for e in check_config(p))
    p.write_text(dev.format(0) + stream.format("face_top"))
    (err,) = check_config(p)
    assert err.startswith("rig:") and "face_top" in err


def test_unreadable_config(tmp_path):
    assert "cannot read config file" in check_config(tmp_path / "nope.toml")[0]
    with pytest.raises(ConfigError, match="nope.toml"):
        load_config(tmp_path / "nope.toml")


def test_config_check_command(tmp_path):
    from gazetable.cli.main import app

    runner = CliRunner()
    good = _example_with_rig(tmp_path)
    r = runner.invoke(app, ["config", "check", str(good)])
    assert r.exit_code == 0 and "OK" in r.output
    bad = tmp_path / "bad.toml"
    bad.write_text(BAD)
    r = runner.invoke(app, ["config", "check", str(bad)])
    assert r.exit_code == 1
    assert "(line 12)" in r.output and "4 error(s)" in r.output
