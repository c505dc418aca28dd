"""Shipped JSON Schemas equal the generated ones; every wire type round-trips and validates."""

from __future__ import annotations

import json

import jsonschema
import pytest

from gazetable.core.types import (AttentionEstimate, Cue, Episode, GazeRay, Marker, RobotPose, SensorHealth,
                                  TableObject)
from gazetable.service.bus import BusConfig, BusConfigError, TableKeys
from gazetable.service.bus.config import zenoh_config
from gazetable.service.bus.payloads import objects_payload, session_payload, state_payload
from gazetable.service.bus.schemas import generate, load_schema, main, schema_dir, stale_files

OBJ = TableObject("cup", "red cup", (100.0, -20.0, 40.0), (60.0, 60.0, 80.0), (0.1, -0.2), 80.0,
                  123)
HEALTH = SensorHealth("oak_child", "degraded", 12.5, 3, 1, 0.2, 0, "slow", 99)
ATT = AttentionEstimate(5, {"cup": 0.6, "robot": 0.3, "elsewhere": 0.1}, "cup", 0.6, "face_left")
SAMPLES = {
    "gaze": GazeRay(1, (0.0, 1.0, 2.0), (1.0, 0.0, 0.0), 0.8, "face_centre", "held",
                    left_direction=(1.0, 0.0, 0.0), reason="blink"),
    "attention": ATT,
    "episode": Episode("joint_attention", "cup", 1, 2, 1e-9, 0.7, "c1", 0.4, True, "looked"),
    "health": HEALTH, "object": OBJ,
    "cue": Cue(3, "robot", "cup", "c1"),
    "marker": Marker(4, "sync_flash", "event_box", "led", None),
    "robot_pose": RobotPose(5, (600.0, 40.0, 330.0), (0.0, 0.0, 0.0, 1.0), 15.0),
}


def test_shipped_schemas_equal_generated() -> None:
    assert stale_files(schema_dir()) == []
    assert sorted(p.name for p in schema_dir().glob("*.schema.json")) == sorted(
        f"{k}.schema.json" for k in generate())


def test_generator_check_detects_a_stale_file(tmp_path) -> None:  # type: ignore[no-untyped-def]
    assert main(["--out", str(tmp_path)]) == 0
    assert main(["--out", str(tmp_path), "--check"]) == 0
    (tmp_path / "cue.schema.json").write_text("{}\n")
    assert stale_files(tmp_path) == ["cue.schema.json"]
    assert main(["--out", str(tmp_path), "--check"]) == 1


@pytest.mark.parametrize("stem", sorted(SAMPLES))
def test_round_trip_and_validate(stem: str) -> None:
    msg = SAMPLES[stem]
    wire = json.loads(json.dumps(msg.to_dict()))
    assert type(msg).from_dict(wire) == msg
    jsonschema.validate(wire, load_schema(stem))
    bad = dict(wire, extra_field=1)
    with pytest.raises(jsonschema.ValidationError):
        jsonschema.validate(bad, load_schema(stem))


def test_envelopes_validate() -> None:
    sess = session_payload(table_id="t", session_id=None, child_code=None, started_ns=None,
                           running=False, frames=0)
    jsonschema.validate(sess, load_schema("session"))
    jsonschema.validate(objects_payload([OBJ], t_ns=9), load_schema("objects"))
    st = state_payload(table_id="t", t_ns=1, objects=[OBJ], tracking_sensor="face_left",
                       selection_reason="frontal", health={"oak_child": HEALTH}, session=sess,
                       attention=ATT)
    jsonschema.validate(json.loads(json.dumps(st)), load_schema("state"))
    st["health"]["oak_child"]["state"] = "exploded"
    with pytest.raises(jsonschema.ValidationError):
        jsonschema.validate(st, load_schema("state"))


def test_config_errors_name_the_field() -> None:
    with pytest.raises(BusConfigError, match="bus.table_id"):
        BusConfig(table_id="a/b")
    with pytest.raises(BusConfigError, match="bus.listen"):
        BusConfig(listen=("127.0.0.1:7447",))
    with pytest.raises(BusConfigError, match="bus.connect"):
        BusConfig(mode="client")
    with pytest.raises(BusConfigError, match="bus.mode"):
        BusConfig(mode="broker")  # type: ignore[arg-type]
    with pytest.raises(BusConfigError, match="health key"):
        TableKeys("t").health("a/*")
    conf = zenoh_config(BusConfig(listen=("tcp/127.0.0.1:17999",)))
    assert json.loads(conf.get_json("scouting/multicast/enabled")) is False
    assert json.loads(conf.get_json("listen/endpoints")) == ["tcp/127.0.0.1:17999"]
