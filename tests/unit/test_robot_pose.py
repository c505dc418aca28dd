"""The robot's head pose as the attention stage's robot target: checks, staleness, the fallback;
the reference client's pose message."""

from __future__ import annotations

import json

import jsonschema
import numpy as np
import pytest

from gazetable.core.rig import default_rig
from gazetable.core.types import RobotPose
from gazetable.robot.pose import PoseSender, head_rotation, pose_message, quaternion_wxyz
from gazetable.service.attention.robot_pose import RobotPoseInput
from gazetable.service.attention.stages import static_targets
from gazetable.service.bus.schemas import load_schema

RIG = default_rig()
REST = np.asarray(RIG.targets["robot"].position_mm, dtype=float)
Q0 = (0.0, 0.0, 0.0, 1.0)  # 180 deg about z: facing the child


class Clock:
    def __init__(self) -> None:
        self.ns = 10**9

    def __call__(self) -> int:
        return self.ns


def _robot(objs):  # type: ignore[no-untyped-def]
    return next(o for o in objs if o.object_id == "robot")


def test_a_fresh_pose_moves_the_robot_target_then_it_falls_back_flagged() -> None:
    clock = Clock()
    inp = RobotPoseInput.from_rig(RIG, clock=clock)
    objs = static_targets(RIG, 0)
    assert _robot(inp.apply(objs)).centroid_mm == tuple(REST) and not _robot(inp.apply(objs)).stale
    inp.put(RobotPose(1, (600.0, 120.0, 330.0), Q0))
    got = _robot(inp.apply(objs))
    assert got.centroid_mm == (600.0, 120.0, 330.0) and not got.stale
    assert _robot(inp.apply(objs)).extent_mm == _robot(objs).extent_mm
    clock.ns += 1_100_000_000  # none for 1.1 s: the rig's point again, flagged
    got = _robot(inp.apply(objs))
    assert got.centroid_mm == tuple(REST) and got.stale
    s = inp.stats()
    assert s["ok"] == 1 and s["frames_posed"] == 2 and s["frames_fallback"] == 1


@pytest.mark.parametrize("pose,kind", [
    (RobotPose(1, (float("nan"), 0.0, 300.0), Q0), "malformed"),
    (RobotPose(1, (600.0, 0.0, 300.0), (0.0, 0.0, 0.0, 2.0)), "malformed"),
    (RobotPose(1, (600.0, 0.0, 300.0), Q0, latency_ms=-5.0), "malformed"),
    (RobotPose(1, (600.0, 0.0, 300.0), Q0, latency_ms=5000.0), "malformed"),
    (RobotPose(1, (-600.0, 0.0, 300.0), Q0), "malformed"),  # 1.25 m from the rig's point
    (RobotPose(1, (600.0, 0.0, 300.0), Q0, target_id="dog"), "malformed"),
])
def test_bad_poses_are_counted_and_change_nothing(pose: RobotPose, kind: str) -> None:
    inp = RobotPoseInput.from_rig(RIG)
    inp.put(pose)
    assert inp.stats()[kind] == 1 and inp.stats()["ok"] == 0
    assert _robot(inp.apply(static_targets(RIG, 0))).centroid_mm == tuple(REST)


def test_a_pose_not_newer_on_the_robots_clock_is_stale() -> None:
    inp = RobotPoseInput.from_rig(RIG)
    inp.put(RobotPose(50, (600.0, 10.0, 330.0), Q0))
    inp.put(RobotPose(50, (500.0, 10.0, 330.0), Q0))
    inp.put(RobotPose(40, (500.0, 10.0, 330.0), Q0))
    assert inp.stats()["stale"] == 2
    assert _robot(inp.apply(static_targets(RIG, 0))).centroid_mm == (600.0, 10.0, 330.0)


@pytest.mark.parametrize("yaw,pitch", [(0.0, 0.0), (30.0, -20.0), (-80.0, 45.0), (179.0, 0.0)])
def test_reference_client_pose_is_valid_and_its_quaternion_is_its_rotation(yaw: float, pitch: float) -> None:
    msg = pose_message(REST, offset_mm=np.array([-20.0, 30.0, 5.0]), yaw_deg=yaw, pitch_deg=pitch, t_ns=5)
    jsonschema.validate(json.loads(json.dumps(msg)), load_schema("robot_pose"))
    pose = RobotPose.from_dict(msg)
    w, x, y, z = pose.orientation_wxyz
    R = np.array([[1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
                  [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
                  [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)]])
    assert np.allclose(R, head_rotation(yaw, pitch), atol=1e-9)
    assert np.allclose(pose.position_mm, REST + [-20.0, 30.0, 5.0])
    assert quaternion_wxyz(np.eye(3)) == pytest.approx((1.0, 0.0, 0.0, 0.0))


def test_reference_client_registers_on_the_first_objects_message_only() -> None:
    sent: list[dict] = []
    ps = PoseSender(sent.append, rate_hz=10.0)
    ps.on_objects({"objects": [{"object_id": "robot", "kind": "robot", "centroid_mm": [650.0, 0.0, 350.0]}]})
    ps.on_objects({"objects": [{"object_id": "robot", "kind": "robot", "centroid_mm": [1.0, 2.0, 3.0]}]})
    assert ps.rest_mm is not None and ps.rest_mm.tolist() == [650.0, 0.0, 350.0]
    with pytest.raises(ValueError, match="rate"):
        PoseSender(sent.append, rate_hz=0.0)
