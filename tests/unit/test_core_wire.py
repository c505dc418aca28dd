"""Round trips and errors of the wire messages (core/types.py, core/wire.py)."""

import json
import math

import jsonschema
import pytest

from gazetable.core.types import (WIRE_TYPES, AttentionEstimate, Cue, Episode, GazeRay, Marker, RobotPose,
                                  SensorHealth, TableObject)
from gazetable.core.wire import WireError

SAMPLES = [
    GazeRay(t_ns=123, origin_mm=(-650.0, 0.0, 300.0), direction=(1.0, 0.0, 0.0), confidence=0.9,
            sensor_id="face_centre", left_direction=(0.99, 0.1, 0.0), head_yaw_deg=12.5, reason="tracking"),
    AttentionEstimate(t_ns=5, posterior={"obj1": 0.7, "robot": 0.2, "elsewhere": 0.1}, map_target="obj1",
                      map_probability=0.7, sensor_id="face_left", gaze_confidence=0.8),
    Episode(kind="joint_attention", target="obj1", start_ns=1, end_ns=2_000_000_001, duration_s=2.0,
            mean_posterior=0.8, cue_id="c1", latency_s=0.7, success=True, caption="the red ball on your left"),
    SensorHealth(sensor_id="oak_table", state="stalled", fps=0.0, drops=3, reconnects=1, last_frame_age_s=1.4),
    TableObject(object_id="obj1", label="small red box", centroid_mm=(100.0, 50.0, 30.0),
                extent_mm=(60.0, 60.0, 60.0), mean_uv=(-20.0, 60.0), size_mm=60.0, last_seen_ns=99),
    Cue(t_ns=7, who="robot", target_id="obj1", cue_id="c1"),
    Marker(t_ns=8, kind="reward", source="bus", note="well done", target_id="obj1"),
    RobotPose(t_ns=9, position_mm=(650.0, 0.0, 350.0), orientation_wxyz=(0.0, 0.0, 0.0, 1.0), latency_ms=12.0),
]


def test_every_wire_type_has_a_sample():
    assert {type(s) for s in SAMPLES} == set(WIRE_TYPES)


@pytest.mark.parametrize("msg", SAMPLES, ids=lambda m: type(m).__name__)
def test_round_trip_through_json(msg):
    d = json.loads(json.dumps(msg.to_dict()))
    assert d["schema"] == type(msg).SCHEMA
    assert type(msg).from_dict(d) == msg
    jsonschema.validate(d, type(msg).json_schema())


def test_nan_travels_as_null_and_comes_back_nan():
    g = GazeRay(t_ns=1, origin_mm=(0.0, 0.0, 0.0), direction=(1.0, 0.0, 0.0), confidence=math.nan, sensor_id="x")
    d = g.to_dict()
    assert d["confidence"] is None
    assert math.isnan(GazeRay.from_dict(d).confidence)


@pytest.mark.parametrize("mutate, needle", [
    (lambda d: d.update(schema="gazetable.cue/9"), "Cue.schema"),
    (lambda d: d.pop("target_id"), "Cue.target_id: missing"),
    (lambda d: d.update(who="dog"), "Cue.who"),
    (lambda d: d.update(t_ns="soon"), "Cue.t_ns"),
    (lambda d: d.update(extra=1), "unknown fields"),
])
def test_bad_messages_name_the_field(mutate, needle):
    d = Cue(t_ns=7, who="robot", target_id="obj1").to_dict()
    mutate(d)
    with pytest.raises(WireError, match=needle.replace(".", r"\.")):
        Cue.from_dict(d)


def test_not_an_object_is_refused():
    with pytest.raises(WireError, match="Marker: expected a JSON object"):
        Marker.from_dict([1, 2])


def test_schema_rejects_what_from_dict_rejects():
    d = Marker(t_ns=8, kind="reward", source="bus").to_dict()
    d["kind"] = "party"
    with pytest.raises(jsonschema.ValidationError):
        jsonschema.validate(d, Marker.json_schema())
