"""The rig file: defaults, round trip, and errors that name the file and field."""

import numpy as np
import pytest
import tomli_w

from gazetable.core.rig import DEFAULT_RIG_PATH, RigError, default_rig, load_rig, rig_to_dict, save_rig


def test_default_rig_matches_the_design():
    rig = default_rig()
    assert sorted(rig.sensors) == ["face_centre", "face_left", "face_right", "oak_child", "oak_table"]
    eye = rig.child_eye_mm
    for sid in ("face_right", "face_centre", "face_left"):
        s = rig.sensors[sid]
        assert s.camera.width == 1280 and s.camera.height == 720
        assert s.camera.hfov_deg == pytest.approx(70, abs=0.01)
        assert np.linalg.norm(s.T_table_sensor.t - eye) == pytest.approx(600, abs=0.5)
        assert s.T_table_sensor.t[2] == pytest.approx(eye[2] - 120)
        uv, ok = s.camera.project(s.T_table_sensor.inverse().apply(eye[None]))
        assert ok[0] and np.allclose(uv[0], [s.camera.cx, s.camera.cy], atol=1e-6)
    assert rig.sensors["oak_child"].T_table_sensor.t[2] == pytest.approx(100)
    top = rig.sensors["oak_table"]
    corners = np.array([[x, y, 0.0] for x in (-600, 600) for y in (-400, 400)] + [[650, 0, 350]])
    uv, ok = top.camera.project(top.T_table_sensor.inverse().apply(corners))
    assert ok.all() and (uv >= 0).all() and (uv[:, 0] < 640).all() and (uv[:, 1] < 400).all()
    assert rig.targets["robot"].position_mm.tolist() == [650, 0, 350]


def test_round_trip(tmp_path):
    rig = default_rig()
    save_rig(rig, tmp_path / "rig.toml")
    back = load_rig(tmp_path / "rig.toml")
    assert rig_to_dict(back) == rig_to_dict(rig)


def _write(tmp_path, text):
    p = tmp_path / "bad.toml"
    p.write_text(text)
    return p


def test_errors_name_file_and_field(tmp_path):
    good = DEFAULT_RIG_PATH.read_text()
    with pytest.raises(RigError, match=r"bad\.toml: version: expected 1, got 7"):
        load_rig(_write(tmp_path, good.replace("version = 1", "version = 7", 1)))
    d = rig_to_dict(default_rig())
    d["sensors"]["face_left"]["fx"] = "wide"
    with pytest.raises(RigError, match=r"bad\.toml: sensors\.face_left\.fx: expected a finite number"):
        load_rig(_write(tmp_path, tomli_w.dumps(d)))
    del d["sensors"]["face_left"]["fx"]
    with pytest.raises(RigError, match=r"sensors\.face_left\.fx: missing"):
        load_rig(_write(tmp_path, tomli_w.dumps(d)))
    with pytest.raises(RigError, match="not valid TOML"):
        load_rig(_write(tmp_path, "version = [1,"))
    with pytest.raises(RigError, match="cannot read rig file"):
        load_rig(tmp_path / "nope.toml")


def test_bad_rotation_is_refused(tmp_path):
    d = rig_to_dict(default_rig())
    d["sensors"]["oak_child"]["rotation"][0][0] = 3.0
    p = tmp_path / "r.toml"
    p.write_text(tomli_w.dumps(d))
    with pytest.raises(RigError, match=r"sensors\.oak_child\.rotation: not a rotation"):
        load_rig(p)


def test_require_names_missing_sensors():
    with pytest.raises(RigError, match=r"lacks configured sensor\(s\) \['face_top'\]"):
        default_rig().require(["face_left", "face_top"])


def test_serial_and_latency_round_trip_and_errors(tmp_path):
    import dataclasses

    from gazetable.core.rig import SensorLatency

    rig = default_rig()
    s = dataclasses.replace(rig.sensors["face_left"], serial="A1B2C3D4",
                            latency=SensorLatency(45_250_000, 1_100_000, 20, "2026-12-21"))
    rig = dataclasses.replace(rig, sensors={**rig.sensors, "face_left": s})
    save_rig(rig, tmp_path / "rig.toml")
    back = load_rig(tmp_path / "rig.toml")
    assert back.sensors["face_left"].serial == "A1B2C3D4"
    assert back.sensors["face_left"].latency == SensorLatency(45_250_000, 1_100_000, 20, "2026-12-21")
    assert back.latency_offsets_ns() == {"face_left": 45_250_000}
    assert default_rig().latency_offsets_ns() == {}
    d = rig_to_dict(rig)
    d["sensors"]["face_left"]["latency"]["spread_ms"] = -1
    with pytest.raises(RigError, match=r"sensors\.face_left\.latency: ms must be within"):
        load_rig(_write(tmp_path, tomli_w.dumps(d)))
    d["sensors"]["face_left"]["latency"] = 45
    with pytest.raises(RigError, match=r"sensors\.face_left\.latency: expected a table"):
        load_rig(_write(tmp_path, tomli_w.dumps(d)))
