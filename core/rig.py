"""The rig file: every sensor's intrinsics, distortion and pose in the table frame.

A rig is TOML, versioned (``version = 1``). Sensor poses are ``T_table_sensor`` given as
``position_mm`` (the optical centre) and ``rotation`` (3x3, columns = the sensor's x, y, z axes
in table coordinates). A sensor may also record the ``serial`` of the device it was calibrated
with and its measured ``latency`` (``gazetable calibrate sync``: how far its frame stamps lag the
exposure, with spread, flash count and date), which the synchronizer subtracts from every stamp.
Errors name the file and the field so a clinic's IT person can fix them.
"""

from __future__ import annotations

import math
import tomllib
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal

import numpy as np
import tomli_w

from gazetable.core.camera import CameraModel
from gazetable.core.geometry import Pose

RIG_VERSION = 1
SensorRole = Literal["face_cam", "child_depth", "table_depth"]
TargetKind = Literal["robot", "therapist", "area", "object"]
DEFAULT_RIG_PATH = Path(__file__).parent / "data" / "default_rig.toml"


class RigError(ValueError):
    """A rig file that cannot be used; the message names the file and the field."""


@dataclass(frozen=True, slots=True)
class SensorLatency:
    """A sensor's measured lag of its frame stamps behind the exposure (the event box's flash)."""

    offset_ns: int
    spread_ns: int
    flashes: int
    date: str


@dataclass(frozen=True, slots=True)
class SensorSpec:
    """One sensor of the rig."""

    sensor_id: str
    model: str
    role: SensorRole
    camera: CameraModel
    T_table_sensor: Pose
    has_depth: bool = False
    rms_px: float = 0.0
    date: str = ""
    serial: str = ""
    latency: SensorLatency | None = None


@dataclass(frozen=True, slots=True)
class Target:
    """A static target in the table frame (robot head, therapist, named area)."""

    target_id: str
    kind: TargetKind
    position_mm: np.ndarray
    size_mm: np.ndarray
    label: str = ""


@dataclass(frozen=True, slots=True)
class Rig:
    """All sensors, the table and the static targets."""

    sensors: dict[str, SensorSpec]
    table_size_mm: tuple[float, float] = (1200.0, 800.0)
    table_plane: tuple[float, float, float, float] = (0.0, 0.0, 1.0, 0.0)
    targets: dict[str, Target] = field(default_factory=dict)
    child_eye_mm: np.ndarray = field(default_factory=lambda: np.array([-650.0, 0.0, 300.0]))
    name: str = ""
    date: str = ""
    software: str = ""
    version: int = RIG_VERSION

    def sensor(self, sensor_id: str) -> SensorSpec:
        try:
            return self.sensors[sensor_id]
        except KeyError:
            raise RigError(f"rig {self.name!r}: no sensor {sensor_id!r} (has {sorted(self.sensors)})") from None

    def by_role(self, role: SensorRole) -> list[SensorSpec]:
        return [s for s in self.sensors.values() if s.role == role]

    def require(self, sensor_ids: list[str]) -> None:
        """Refuse a rig that lacks any configured sensor, naming them."""
        missing = [s for s in sensor_ids if s not in self.sensors]
        if missing:
            raise RigError(f"rig {self.name!r} lacks configured sensor(s) {missing}; has {sorted(self.sensors)}")

    def latency_offsets_ns(self) -> dict[str, int]:
        """The measured latency of every sensor that has one (sensor id -> ns)."""
        return {sid: s.latency.offset_ns for sid, s in self.sensors.items() if s.latency is not None}


def _num(d: dict[str, Any], key: str, where: str, *, default: float | None = None) -> float:
    if key not in d:
        if default is not None:
            return default
        raise RigError(f"{where}.{key}: missing")
    v = d[key]
    if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(float(v)):
        raise RigError(f"{where}.{key}: expected a finite number, got {v!r}")
    return float(v)


def _vec(d: dict[str, Any], key: str, where: str, n: int, *, default: list[float] | None = None) -> np.ndarray:
    if key not in d:
        if default is not None:
            return np.asarray(default, dtype=float)
        raise RigError(f"{where}.{key}: missing")
    v = d[key]
    try:
        a = np.asarray(v, dtype=float).reshape(-1)
    except (TypeError, ValueError):
        raise RigError(f"{where}.{key}: expected {n} numbers, got {v!r}") from None
    if a.size != n or not np.all(np.isfinite(a)):
        raise RigError(f"{where}.{key}: expected {n} finite numbers, got {v!r}")
    return a


def _sensor(sid: str, d: Any, where: str) -> SensorSpec:
    if not isinstance(d, dict):
        raise RigError(f"{where}: expected a table")
    role = d.get("role")
    if role not in ("face_cam", "child_depth", "table_depth"):
        raise RigError(f"{where}.role: expected face_cam, child_depth or table_depth, got {role!r}")
    w, h = int(_num(d, "width", where)), int(_num(d, "height", where))
    if w <= 0 or h <= 0:
        raise RigError(f"{where}.width/height: must be positive, got {w}x{h}")
    dist = _vec(d, "dist", where, 5, default=[0.0] * 5)
    cam = CameraModel(w, h, _num(d, "fx", where), _num(d, "fy", where), _num(d, "cx", where),
                      _num(d, "cy", where), tuple(float(x) for x in dist))
    if cam.fx <= 0 or cam.fy <= 0:
        raise RigError(f"{where}.fx/fy: must be positive")
    R = _vec(d, "rotation", where, 9).reshape(3, 3)
    if not np.allclose(R.T @ R, np.eye(3), atol=1e-4) or np.linalg.det(R) < 0:
        raise RigError(f"{where}.rotation: not a rotation matrix (orthonormal, det +1)")
    pose = Pose(R, _vec(d, "position_mm", where, 3))
    return SensorSpec(sid, str(d.get("model", "unknown")), role, cam, pose, bool(d.get("has_depth", False)),
                      _num(d, "rms_px", where, default=0.0), str(d.get("date", "")), str(d.get("serial", "")),
                      _latency(d["latency"], f"{where}.latency") if "latency" in d else None)


def _latency(d: Any, where: str) -> SensorLatency:
    if not isinstance(d, dict):
        raise RigError(f"{where}: expected a table (ms, spread_ms, flashes, date)")
    ms, spread = _num(d, "ms", where), _num(d, "spread_ms", where)
    if not -1000.0 < ms < 1000.0 or spread < 0:
        raise RigError(f"{where}: ms must be within +-1000 and spread_ms >= 0, got {ms} and {spread}")
    flashes = _num(d, "flashes", where)
    if flashes < 1 or flashes != int(flashes):
        raise RigError(f"{where}.flashes: expected a whole number >= 1, got {flashes}")
    return SensorLatency(int(round(ms * 1e6)), int(round(spread * 1e6)), int(flashes), str(d.get("date", "")))


def _target(tid: str, d: Any, where: str) -> Target:
    if not isinstance(d, dict):
        raise RigError(f"{where}: expected a table")
    kind = d.get("kind")
    if kind not in ("robot", "therapist", "area", "object"):
        raise RigError(f"{where}.kind: expected robot, therapist, area or object, got {kind!r}")
    return Target(tid, kind, _vec(d, "position_mm", where, 3), _vec(d, "size_mm", where, 3),
                  str(d.get("label", tid)))


def rig_from_dict(data: dict[str, Any], *, source: str = "<rig>") -> Rig:
    """Build a Rig from parsed TOML, raising :class:`RigError` naming ``source`` and the field."""
    version = data.get("version")
    if version != RIG_VERSION:
        raise RigError(f"{source}: version: expected {RIG_VERSION}, got {version!r} (incompatible rig file)")
    sensors_d = data.get("sensors")
    if not isinstance(sensors_d, dict) or not sensors_d:
        raise RigError(f"{source}: sensors: missing or empty")
    sensors = {sid: _sensor(sid, sd, f"{source}: sensors.{sid}") for sid, sd in sensors_d.items()}
    table = data.get("table", {})
    if not isinstance(table, dict):
        raise RigError(f"{source}: table: expected a table")
    size = _vec(table, "size_mm", f"{source}: table", 2, default=[1200.0, 800.0])
    plane = _vec(table, "plane", f"{source}: table", 4, default=[0.0, 0.0, 1.0, 0.0])
    targets_d = data.get("targets", {})
    if not isinstance(targets_d, dict):
        raise RigError(f"{source}: targets: expected a table")
    targets = {tid: _target(tid, td, f"{source}: targets.{tid}") for tid, td in targets_d.items()}
    child = data.get("child", {})
    eye = _vec(child, "eye_mm", f"{source}: child", 3, default=[-650.0, 0.0, 300.0])
    return Rig(sensors, (float(size[0]), float(size[1])), tuple(float(x) for x in plane), targets, eye,
               str(data.get("name", "")), str(data.get("date", "")), str(data.get("software", "")), RIG_VERSION)


def load_rig(path: str | Path) -> Rig:
    """Read a rig file; any problem is a :class:`RigError` naming the file."""
    p = Path(path)
    try:
        text = p.read_text(encoding="utf-8")
    except OSError as exc:
        raise RigError(f"{p}: cannot read rig file: {exc.strerror or exc}") from None
    try:
        data = tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise RigError(f"{p}: not valid TOML: {exc}") from None
    return rig_from_dict(data, source=str(p))


def rig_to_dict(rig: Rig) -> dict[str, Any]:
    sensors = {}
    for sid, s in rig.sensors.items():
        c = s.camera
        sensors[sid] = {
            "model": s.model, "role": s.role, "has_depth": s.has_depth,
            "width": c.width, "height": c.height, "fx": c.fx, "fy": c.fy, "cx": c.cx, "cy": c.cy,
            "dist": [float(x) for x in c.dist],
            "position_mm": [float(x) for x in s.T_table_sensor.t],
            "rotation": [[float(x) for x in row] for row in s.T_table_sensor.R],
            "rms_px": s.rms_px, "date": s.date,
        }
        if s.serial:
            sensors[sid]["serial"] = s.serial
        if s.latency is not None:
            sensors[sid]["latency"] = {"ms": s.latency.offset_ns / 1e6, "spread_ms": s.latency.spread_ns / 1e6,
                                       "flashes": s.latency.flashes, "date": s.latency.date}
    targets = {tid: {"kind": t.kind, "label": t.label, "position_mm": [float(x) for x in t.position_mm],
                     "size_mm": [float(x) for x in t.size_mm]} for tid, t in rig.targets.items()}
    return {
        "version": rig.version, "name": rig.name, "date": rig.date, "software": rig.software,
        "table": {"size_mm": list(rig.table_size_mm), "plane": list(rig.table_plane)},
        "child": {"eye_mm": [float(x) for x in rig.child_eye_mm]},
        "sensors": sensors, "targets": targets,
    }


def save_rig(rig: Rig, path: str | Path) -> None:
    """Write the rig file whole: to a temporary file beside it, then renamed over it."""
    p = Path(path)
    tmp = p.with_name(f".{p.name}.tmp")
    tmp.write_text(tomli_w.dumps(rig_to_dict(rig)), encoding="utf-8")
    tmp.replace(p)


def default_rig() -> Rig:
    """The embedded default rig (issue 3's table), shipped as ``core/data/default_rig.toml``."""
    return load_rig(DEFAULT_RIG_PATH)
