"""Payloads that are not a single core message: the objects list, state and session answers.

Single messages (gaze, attention, episodes, health) travel as their own ``to_dict()``; these
envelopes wrap lists and snapshots and carry their own ``schema`` version so a client can tell
them apart from the messages they hold.
"""

from __future__ import annotations

import logging
from typing import Any, Mapping, Sequence

from gazetable.core.types import (AttentionEstimate, Cue, Episode, GazeRay, Marker, RobotPose, SensorHealth,
                                  TableObject)
from gazetable.core.wire import WireMessage
from gazetable.service.stage import StageFault

logger = logging.getLogger(__name__)

OBJECTS_SCHEMA = "gazetable.objects/1"
STATE_SCHEMA = "gazetable.state/1"
SESSION_SCHEMA = "gazetable.session/1"


def objects_payload(objects: Sequence[TableObject], *, t_ns: int) -> dict[str, Any]:
    """The ``objects`` message: every tracked object at ``t_ns``."""
    return {"schema": OBJECTS_SCHEMA, "t_ns": int(t_ns), "objects": [o.to_dict() for o in objects]}


def session_payload(*, table_id: str, session_id: int | None, child_code: str | None,
                    started_ns: int | None, running: bool, frames: int) -> dict[str, Any]:
    """The ``session`` queryable's answer."""
    return {"schema": SESSION_SCHEMA, "table_id": table_id, "session_id": session_id,
            "child_code": child_code, "started_ns": started_ns, "running": running,
            "frames": int(frames)}


def state_payload(*, table_id: str, t_ns: int, objects: Sequence[TableObject],
                  tracking_sensor: str | None, selection_reason: str,
                  health: Mapping[str, SensorHealth], session: Mapping[str, Any],
                  attention: AttentionEstimate | None,
                  stage_faults: Mapping[str, StageFault] | None = None) -> dict[str, Any]:
    """The ``state`` queryable's answer: what a client joining late needs to know."""
    return {"schema": STATE_SCHEMA, "table_id": table_id, "t_ns": int(t_ns),
            "objects": [o.to_dict() for o in objects], "tracking_sensor": tracking_sensor,
            "selection_reason": selection_reason,
            "health": {k: h.to_dict() for k, h in health.items()},
            "session": dict(session),
            "attention": attention.to_dict() if attention is not None else None,
            "stages": {k: f.as_dict() for k, f in (stage_faults or {}).items()}}


def _envelope(schema_id: str, title: str, description: str, props: dict[str, Any],
              defs: dict[str, Any]) -> dict[str, Any]:
    return {"$schema": "https://json-schema.org/draft/2020-12/schema", "$id": schema_id,
            "title": title, "description": description, "type": "object",
            "properties": {"schema": {"const": schema_id}, **props},
            "required": ["schema", *props], "additionalProperties": False, "$defs": defs}


def _inner(msg: type[WireMessage]) -> dict[str, Any]:
    s = msg.json_schema()
    s.pop("$schema", None)
    s.pop("$id", None)
    return s


def envelope_schemas() -> dict[str, dict[str, Any]]:
    """JSON Schemas of the envelopes, keyed by the file stem they ship under."""
    obj = {"TableObject": _inner(TableObject)}
    session_props = {
        "table_id": {"type": "string"}, "session_id": {"type": ["integer", "null"]},
        "child_code": {"type": ["string", "null"]}, "started_ns": {"type": ["integer", "null"]},
        "running": {"type": "boolean"}, "frames": {"type": "integer"},
    }
    session = _envelope(SESSION_SCHEMA, "SessionInfo", "The table's current session.",
                        session_props, {})
    state_props = {
        "table_id": {"type": "string"}, "t_ns": {"type": "integer"},
        "objects": {"type": "array", "items": {"$ref": "#/$defs/TableObject"}},
        "tracking_sensor": {"type": ["string", "null"]},
        "selection_reason": {"type": "string"},
        "health": {"type": "object", "additionalProperties": {"$ref": "#/$defs/SensorHealth"}},
        "session": {"$ref": "#/$defs/SessionInfo"},
        "attention": {"anyOf": [{"$ref": "#/$defs/AttentionEstimate"}, {"type": "null"}]},
        "stages": {"type": "object", "description": "Stages that raised: errors so far, the last one, recently.",
                   "additionalProperties": {"type": "object", "additionalProperties": False,
                                            "required": ["errors", "last_error", "recent"],
                                            "properties": {"errors": {"type": "integer"},
                                                           "last_error": {"type": "string"},
                                                           "recent": {"type": "boolean"}}}},
    }
    session_inner = dict(session)
    for k in ("$schema", "$id", "$defs"):
        session_inner.pop(k)
    return {
        "objects": _envelope(OBJECTS_SCHEMA, "TableObjects", "All tracked objects at one time.",
                             {"t_ns": {"type": "integer"},
                              "objects": {"type": "array",
                                          "items": {"$ref": "#/$defs/TableObject"}}}, obj),
        "session": session,
        "state": _envelope(STATE_SCHEMA, "TableState",
                           "Snapshot: objects, tracking camera, health, session.", state_props,
                           {**obj, "SensorHealth": _inner(SensorHealth),
                            "AttentionEstimate": _inner(AttentionEstimate),
                            "SessionInfo": session_inner}),
    }


# Key (relative to gazetable/<table>/) -> schema file stem; what the README table shows.
KEY_SCHEMAS: dict[str, str] = {
    "gaze": "gaze", "attention": "attention", "episodes": "episode",
    "health/<sensor>": "health", "objects": "objects", "state": "state", "session": "session",
    "cue": "cue", "marker": "marker", "robot/pose": "robot_pose",
}
MESSAGE_SCHEMAS: dict[str, type[WireMessage]] = {
    "gaze": GazeRay, "attention": AttentionEstimate, "episode": Episode, "health": SensorHealth,
    "object": TableObject, "cue": Cue, "marker": Marker, "robot_pose": RobotPose,
}
