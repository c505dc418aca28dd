"""The robot's side of the Zenoh interface: subscribe to episodes/attention/objects, publish cues,
markers and its head pose, and follow the daemon's liveliness token.

Peer mode (default) keeps retrying its connect endpoints, so the robot can start before the
daemon and reconnects after it restarts; client mode (through a clinic's router) retries opening.
"""

from __future__ import annotations

import json
import logging
import threading
import time
from collections.abc import Callable
from typing import Any

import zenoh

from gazetable.robot.messages import Decoder

logger = logging.getLogger(__name__)
Handler = Callable[[dict[str, Any]], None]


def robot_config(*, mode: str = "peer", connect: list[str], listen: list[str] | None = None) -> zenoh.Config:
    c = zenoh.Config()
    c.insert_json5("mode", json.dumps(mode))
    c.insert_json5("scouting/multicast/enabled", "false")
    c.insert_json5("connect/endpoints", json.dumps(connect))
    c.insert_json5("listen/endpoints", json.dumps(listen or []))
    c.insert_json5("connect/exit_on_failure", json.dumps({"router": False, "peer": False, "client": True}))
    c.insert_json5("connect/retry", json.dumps({"period_init_ms": 200, "period_max_ms": 1000,
                                                 "period_increase_factor": 1.5}))
    return c


class RobotBus:
    """Owns one Zenoh session; use as a context manager so the session is always closed."""

    def __init__(self, *, table: str, connect: list[str], mode: str = "peer", decoder: Decoder | None = None,
                 open_timeout_s: float = 60.0) -> None:
        self.table = table
        self.prefix = f"gazetable/{table}"
        self._conf_args = dict(mode=mode, connect=connect)
        self.decoder = decoder or Decoder()
        self.open_timeout_s = open_timeout_s
        self._session: zenoh.Session | None = None
        self._handlers: dict[str, list[Handler]] = {"episodes": [], "attention": [], "objects": []}
        self._subs: list[Any] = []
        self._pubs: dict[str, Any] = {}
        self.alive = threading.Event()
        self.objects: dict[str, dict[str, Any]] = {}
        self.received: dict[str, int] = {"episodes": 0, "attention": 0, "objects": 0}

    def on(self, topic: str, handler: Handler) -> None:
        self._handlers[topic].append(handler)

    def __enter__(self) -> "RobotBus":
        self.open()
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def open(self) -> None:
        deadline = time.monotonic() + self.open_timeout_s
        while True:  # client mode refuses to open without a router: wait for it
            try:
                self._session = zenoh.open(robot_config(**self._conf_args))
                break
            except zenoh.ZError as exc:
                if time.monotonic() > deadline:
                    raise ConnectionError(f"cannot reach gazetable at {self._conf_args['connect']}: {exc}") from None
                logger.info("waiting for gazetable at %s (%s)", self._conf_args["connect"], exc)
                time.sleep(0.5)
        s = self._session
        for topic in self._handlers:
            self._subs.append(s.declare_subscriber(f"{self.prefix}/{topic}", self._dispatcher(topic)))
        self._subs.append(s.liveliness().declare_subscriber(f"{self.prefix}/alive", self._on_alive, history=True))
        for key in ("cue", "marker", "robot/pose"):
            self._pubs[key] = s.declare_publisher(f"{self.prefix}/{key}")

    def _dispatcher(self, topic: str) -> Callable[[zenoh.Sample], None]:
        def cb(sample: zenoh.Sample) -> None:
            msg = self.decoder.decode(sample.payload.to_bytes(), key=str(sample.key_expr))
            if msg is None:
                return
            self.received[topic] += 1
            if topic == "objects":
                self.objects = {o["object_id"]: o for o in msg.get("objects", [])}
            for h in self._handlers[topic]:
                try:
                    h(msg)
                except Exception:  # a handler bug must not kill Zenoh's callback thread
                    logger.exception("handler for %s failed", topic)
        return cb

    def _on_alive(self, sample: zenoh.Sample) -> None:
        if sample.kind == zenoh.SampleKind.PUT:
            if not self.alive.is_set():
                logger.info("gazetable on table %s is up", self.table)
            self.alive.set()
        else:
            logger.warning("gazetable on table %s went away; waiting for it", self.table)
            self.alive.clear()

    def wait_alive(self, timeout_s: float) -> bool:
        # In 0.1 s slices: a SIGTERM the kernel hands to a zenoh thread runs its Python handler
        # only when the main thread next runs bytecode.
        end = time.monotonic() + timeout_s
        while not self.alive.wait(max(0.0, min(0.1, end - time.monotonic()))):
            if time.monotonic() >= end:
                return False
        return True

    def publish(self, key: str, message: dict[str, Any]) -> None:
        self._pubs[key].put(json.dumps(message).encode("utf-8"))

    def close(self) -> None:
        for s in self._subs:
            try:
                s.undeclare()
            except zenoh.ZError:
                pass
        self._subs.clear()
        self._pubs.clear()
        if self._session is not None:
            self._session.close()
            self._session = None
