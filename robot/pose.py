"""The robot's head pose on the bus: ``gazetable/<table>/robot/pose`` at 10 Hz.

A robot knows its head relative to its base from its joints; its base is registered to the
table through the rig's robot target (where the head is at rest, facing the child). The
reference client has no joints: its head is at rest unless told an offset and a turn, and the
rest point comes from ``--rest-mm`` or from the first ``objects`` message's robot target, taken
before this client sends anything (a pose it sent would move that target).
"""

from __future__ import annotations

import logging
import math
import threading
import time
from collections.abc import Callable
from typing import Any

import numpy as np

logger = logging.getLogger(__name__)

SCHEMA = "gazetable.robot_pose/1"
REST_R = np.diag([-1.0, -1.0, 1.0])  # the head faces the child (table -x); its left is table -y


def head_rotation(yaw_deg: float, pitch_deg: float) -> np.ndarray:
    """Head -> table rotation: from rest, yaw about the vertical (+ its left), then pitch (+ up)."""
    cy, sy = math.cos(math.radians(yaw_deg)), math.sin(math.radians(yaw_deg))
    cp, sp = math.cos(math.radians(pitch_deg)), math.sin(math.radians(pitch_deg))
    Rz = np.array([[cy, -sy, 0.0], [sy, cy, 0.0], [0.0, 0.0, 1.0]])
    Ry = np.array([[cp, 0.0, -sp], [0.0, 1.0, 0.0], [sp, 0.0, cp]])
    return REST_R @ Rz @ Ry


def quaternion_wxyz(R: np.ndarray) -> tuple[float, float, float, float]:
    """A unit quaternion (w, x, y, z) of a rotation matrix (Shepperd's method)."""
    m = np.asarray(R, dtype=np.float64)
    tr = float(np.trace(m))
    if tr > 0:
        s = 2.0 * math.sqrt(tr + 1.0)
        q = (0.25 * s, (m[2, 1] - m[1, 2]) / s, (m[0, 2] - m[2, 0]) / s, (m[1, 0] - m[0, 1]) / s)
    else:
        i = int(np.argmax(np.diag(m)))
        j, k = (i + 1) % 3, (i + 2) % 3
        s = 2.0 * math.sqrt(1.0 + m[i, i] - m[j, j] - m[k, k])
        v = [0.0, 0.0, 0.0]
        v[i] = 0.25 * s
        v[j] = (m[j, i] + m[i, j]) / s
        v[k] = (m[k, i] + m[i, k]) / s
        q = ((m[k, j] - m[j, k]) / s, v[0], v[1], v[2])
    n = math.sqrt(sum(c * c for c in q))
    return tuple(float(c / n) for c in q)  # type: ignore[return-value]


def pose_message(rest_mm: np.ndarray, *, offset_mm: np.ndarray, yaw_deg: float, pitch_deg: float,
                 t_ns: int, latency_ms: float = 0.0) -> dict[str, Any]:
    """The ``robot/pose`` payload of a head at ``rest_mm + offset_mm`` turned by yaw and pitch."""
    return {"schema": SCHEMA, "t_ns": int(t_ns),
            "position_mm": [float(v) for v in np.asarray(rest_mm, dtype=np.float64) + offset_mm],
            "orientation_wxyz": list(quaternion_wxyz(head_rotation(yaw_deg, pitch_deg))),
            "latency_ms": float(latency_ms), "target_id": "robot"}


class PoseSender:
    """Publishes the head pose every ``1 / rate_hz`` s on its own thread once the rest point is known."""

    def __init__(self, publish: Callable[[dict[str, Any]], None], *, rate_hz: float = 10.0,
                 rest_mm: np.ndarray | None = None, offset_mm: tuple[float, float, float] = (0.0, 0.0, 0.0),
                 yaw_deg: float = 0.0, pitch_deg: float = 0.0) -> None:
        if rate_hz <= 0:
            raise ValueError(f"pose rate must be > 0 Hz, got {rate_hz}")
        self.publish = publish
        self.period_s = 1.0 / rate_hz
        self.rest_mm = None if rest_mm is None else np.asarray(rest_mm, dtype=np.float64)
        self.offset_mm = np.asarray(offset_mm, dtype=np.float64)
        self.yaw_deg, self.pitch_deg = float(yaw_deg), float(pitch_deg)
        self.sent = 0
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name="robot-pose", daemon=True)

    def on_objects(self, msg: dict[str, Any]) -> None:
        """Take the rest point from the first objects message with a robot target (before sending)."""
        if self.rest_mm is not None:
            return
        robot = next((o for o in msg.get("objects", []) if o.get("kind") == "robot"), None)
        if robot is not None:
            self.rest_mm = np.asarray(robot["centroid_mm"], dtype=np.float64)
            logger.info("robot head registered at %s mm (the rig's robot target)", self.rest_mm.round(1).tolist())

    def start(self) -> "PoseSender":
        self._thread.start()
        return self

    def _run(self) -> None:
        next_s = time.monotonic()
        while not self._stop.wait(max(0.0, next_s - time.monotonic())):
            next_s += self.period_s
            if self.rest_mm is None:
                continue
            try:
                self.publish(pose_message(self.rest_mm, offset_mm=self.offset_mm, yaw_deg=self.yaw_deg,
                                          pitch_deg=self.pitch_deg, t_ns=time.monotonic_ns()))
                self.sent += 1
            except Exception:  # a closed session at shutdown must not print a traceback per tick
                logger.debug("robot pose not sent", exc_info=True)

    def stop(self) -> None:
        self._stop.set()
        if self._thread.is_alive():
            self._thread.join(2.0)
