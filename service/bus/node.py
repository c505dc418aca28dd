"""The daemon's one Zenoh session: publishers, liveliness, queryables and input subscribers.

Publishers are declared once when the bus opens (health ones once per sensor, on first use),
so a frame costs one JSON encode and one ``put``. Our own subscribers take only remote
samples, so a marker we publish (from the event box) does not come back to us as input.
"""

from __future__ import annotations

import json
import logging
import os
import socket
import threading
import time
from typing import Any, Callable, Mapping, Sequence

import zenoh

from gazetable.core.types import (AttentionEstimate, Cue, Episode, GazeRay, Marker, RobotPose, SensorHealth,
                                  TableObject)
from gazetable.service.bus.config import BusConfig, TableKeys, zenoh_config
from gazetable.service.bus.inputs import InputDecoder
from gazetable.service.bus.payloads import objects_payload, session_payload, state_payload
from gazetable.service.stage import StageFault

logger = logging.getLogger(__name__)

_JSON = zenoh.Encoding.APPLICATION_JSON


def encode_payload(data: Mapping[str, Any]) -> bytes:
    """The bytes a message travels as: compact UTF-8 JSON, no NaN (the wire uses null)."""
    return json.dumps(data, separators=(",", ":"), allow_nan=False).encode("utf-8")


class BusClosedError(RuntimeError):
    """Publishing on a bus that is not open."""


class TableInUseError(RuntimeError):
    """Another daemon already serves this table id on the reachable Zenoh network."""


_OWNER_WAIT_S = 1.0  # how long a start waits for an existing owner's answers


class TableBus:
    """One table on Zenoh. Use as a context manager or call :meth:`open` / :meth:`close`.

    ``on_cue`` / ``on_marker`` / ``on_robot_pose`` receive decoded inputs (e.g.
    ``EventInbox.put_cue``, ``RobotPoseInput.put``); they run on Zenoh's thread and must not block.
    """

    def __init__(self, config: BusConfig, *, on_cue: Callable[[Cue], object] | None = None,
                 on_marker: Callable[[Marker], object] | None = None,
                 on_robot_pose: Callable[[RobotPose], object] | None = None) -> None:
        self.config = config
        self.keys = TableKeys(config.table_id)
        self._cue_in = InputDecoder("cue", Cue, on_cue or (lambda _m: None))
        self._marker_in = InputDecoder("marker", Marker, on_marker or (lambda _m: None))
        self._pose_in = InputDecoder("robot_pose", RobotPose, on_robot_pose or (lambda _m: None))
        self._session: zenoh.Session | None = None
        self._pubs: dict[str, zenoh.Publisher] = {}
        self._decls: list[Any] = []
        self._lock = threading.Lock()
        self._published: dict[str, int] = {}
        self._state: dict[str, Any] = {"objects": [], "tracking_sensor": None,
                                       "selection_reason": "", "health": {},
                                       "attention": None, "t_ns": 0, "stage_faults": {}}
        self._sess_info: dict[str, Any] = {"session_id": None, "child_code": None,
                                           "started_ns": None, "running": False, "frames": 0}

    # -- lifecycle -------------------------------------------------------------------------
    @property
    def session(self) -> zenoh.Session:
        if self._session is None:
            raise BusClosedError(f"bus of table {self.config.table_id!r} is not open")
        return self._session

    def open(self) -> "TableBus":
        """Open the session and declare everything; raises ``zenoh.ZError`` if it cannot listen."""
        if self._session is not None:
            return self
        s = zenoh.open(zenoh_config(self.config))
        k = self.keys
        try:
            self._refuse_if_served(s)
        except BaseException:
            s.close()
            raise
        self._session = s
        P = zenoh.Priority
        # Per-frame streams: a late sample is worth less than the next one, so drop under
        # congestion; express sends each at once instead of waiting to fill a batch.
        fast = dict(encoding=_JSON, express=True, congestion_control=zenoh.CongestionControl.DROP)
        # Episodes, objects and markers are rare and matter: block rather than drop, and
        # express too (without it Zenoh may hold one up to its 1 ms batching time limit).
        sure = dict(encoding=_JSON, express=True, congestion_control=zenoh.CongestionControl.BLOCK,
                    reliability=zenoh.Reliability.RELIABLE)
        # Priorities only order the session's queues under congestion: what the robot acts on
        # (attention, episodes, markers) before the raw gaze ray and the object list.
        self._pubs = {
            "gaze": s.declare_publisher(k.gaze, priority=P.DATA_HIGH, **fast),
            "attention": s.declare_publisher(k.attention, priority=P.REAL_TIME, **fast),
            "episodes": s.declare_publisher(k.episodes, priority=P.INTERACTIVE_HIGH, **sure),
            "objects": s.declare_publisher(k.objects, priority=P.DATA, **sure),
            "marker": s.declare_publisher(k.marker, priority=P.INTERACTIVE_HIGH, **sure),
        }
        remote = zenoh.Locality.REMOTE
        owner = encode_payload({"pid": os.getpid(), "host": socket.gethostname(), "table_id": self.config.table_id})
        self._decls = [
            s.liveliness().declare_token(k.alive),
            s.declare_queryable(self._owner_key, lambda q: q.reply(self._owner_key, owner, encoding=_JSON)),
            s.declare_queryable(k.state, self._answer_state),
            s.declare_queryable(k.session, self._answer_session),
            s.declare_subscriber(k.cue, lambda smp: self._cue_in.feed(smp.payload.to_bytes()),
                                 allowed_origin=remote),
            s.declare_subscriber(k.marker,
                                 lambda smp: self._marker_in.feed(smp.payload.to_bytes()),
                                 allowed_origin=remote),
            s.declare_subscriber(k.robot_pose, lambda smp: self._pose_in.feed(smp.payload.to_bytes()),
                                 allowed_origin=remote),
        ]
        logger.info("bus open: table %s, mode %s, listen %s, connect %s", self.config.table_id,
                    self.config.mode, list(self.config.listen), list(self.config.connect))
        return self

    @property
    def _owner_key(self) -> str:
        return f"{self.keys.prefix}/owner"

    def _refuse_if_served(self, s: zenoh.Session) -> None:
        """Two daemons on one table id would interleave their gaze streams: refuse, naming the other."""
        if not list(s.liveliness().get(self.keys.alive, timeout=_OWNER_WAIT_S)):
            return
        who = "another process"
        for reply in s.get(self._owner_key, timeout=_OWNER_WAIT_S):
            try:
                info = json.loads(reply.ok.payload.to_bytes())
                who = f"process {int(info['pid'])} on host {info['host']}"
                break
            except (AttributeError, KeyError, TypeError, ValueError):  # an error reply or an old peer
                continue
        raise TableInUseError(f"table {self.config.table_id!r} is already served by {who} "
                              f"(its liveliness token {self.keys.alive} is on the bus); stop it first "
                              "or give this table another table_id")

    def close(self) -> None:
        """Undeclare everything (the liveliness token goes away) and close the session."""
        s, self._session = self._session, None
        if s is None:
            return
        for d in [*self._decls, *self._pubs.values()]:
            try:
                d.undeclare()
            except Exception as exc:  # closing must finish even if one entity is gone
                logger.debug("undeclare failed: %s", exc)
        self._decls, self._pubs = [], {}
        s.close()
        logger.info("bus closed: table %s", self.config.table_id)

    def __enter__(self) -> "TableBus":
        return self.open()

    def __exit__(self, *exc: object) -> None:
        self.close()

    # -- publishing -----------------------------------------------------------------------
    def _put(self, name: str, data: Mapping[str, Any]) -> None:
        pub = self._pubs.get(name)
        if pub is None:
            if self._session is None:
                raise BusClosedError(f"bus of table {self.config.table_id!r} is not open")
            pub = self._session.declare_publisher(
                self.keys.health(name.split("/", 1)[1]), encoding=_JSON, express=True,
                congestion_control=zenoh.CongestionControl.BLOCK)
            self._pubs[name] = pub
        pub.put(encode_payload(data))
        self._published[name] = self._published.get(name, 0) + 1

    def publish_gaze(self, ray: GazeRay) -> None:
        self._put("gaze", ray.to_dict())

    def publish_attention(self, est: AttentionEstimate) -> None:
        self._put("attention", est.to_dict())

    def publish_episode(self, episode: Episode) -> None:
        self._put("episodes", episode.to_dict())

    def publish_health(self, health: SensorHealth) -> None:
        self._put(f"health/{health.sensor_id}", health.to_dict())

    def publish_objects(self, objects: Sequence[TableObject], *, t_ns: int) -> None:
        self._put("objects", objects_payload(objects, t_ns=t_ns))

    def publish_marker(self, marker: Marker) -> None:
        """Tell other clients about a marker made here (event box, API)."""
        self._put("marker", marker.to_dict())

    # -- state for the queryables ---------------------------------------------------------
    def update_state(self, *, t_ns: int, objects: Sequence[TableObject] | None = None,
                     tracking_sensor: str | None = None, selection_reason: str = "",
                     health: Mapping[str, SensorHealth] | None = None,
                     attention: AttentionEstimate | None = None,
                     stage_faults: Mapping[str, StageFault] | None = None) -> None:
        """Replace the snapshot the ``state`` queryable answers with (None keeps a part)."""
        with self._lock:
            st = self._state
            st["t_ns"] = int(t_ns)
            st["tracking_sensor"] = tracking_sensor
            st["selection_reason"] = selection_reason
            if objects is not None:
                st["objects"] = list(objects)
            if health is not None:
                st["health"] = dict(health)
            if attention is not None:
                st["attention"] = attention
            if stage_faults is not None:
                st["stage_faults"] = dict(stage_faults)
            if self._sess_info["running"]:
                self._sess_info["frames"] += 1

    def set_session(self, *, session_id: int | None, child_code: str | None,
                    running: bool, started_ns: int | None = None) -> None:
        """What the ``session`` queryable reports; the frame counter restarts with a session."""
        with self._lock:
            new = session_id != self._sess_info["session_id"]
            self._sess_info.update(session_id=session_id, child_code=child_code, running=running)
            if new:
                self._sess_info["frames"] = 0
                self._sess_info["started_ns"] = (started_ns if started_ns is not None
                                                 else time.monotonic_ns())

    def _session_dict(self) -> dict[str, Any]:
        return session_payload(table_id=self.config.table_id, **self._sess_info)

    def state_snapshot(self) -> dict[str, Any]:
        with self._lock:
            st = dict(self._state)
            sess = self._session_dict()
        return state_payload(table_id=self.config.table_id, session=sess, **st)

    def _answer_state(self, query: zenoh.Query) -> None:
        query.reply(self.keys.state, encode_payload(self.state_snapshot()), encoding=_JSON)

    def _answer_session(self, query: zenoh.Query) -> None:
        with self._lock:
            data = self._session_dict()
        query.reply(self.keys.session, encode_payload(data), encoding=_JSON)

    def wait_for_subscribers(self, name: str = "attention", *, timeout_s: float = 5.0) -> bool:
        """True once some subscriber matches publisher ``name`` (subscriptions take a moment
        to propagate; benches and tests wait for it before counting)."""
        pub = self._pubs.get(name)
        if pub is None:
            raise KeyError(f"no publisher {name!r}; have {sorted(self._pubs)}")
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            if pub.matching_status.matching:
                return True
            time.sleep(0.01)
        return False

    def stats(self) -> dict[str, Any]:
        """Published counts per key and input counts (``ok``, fault kinds, ``malformed``)."""
        return {"published": dict(self._published), "cue": self._cue_in.stats(),
                "marker": self._marker_in.stats(), "robot_pose": self._pose_in.stats()}
