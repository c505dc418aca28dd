"""Scenario files: a TOML script of the child over time (see ``scenarios/*.toml``).

Top level: ``name``, ``description``, ``duration_s``, ``fps``; tables ``[child]`` (``ipd_mm``,
``position_mm`` eye midpoint, ``face`` identity (head.IDENTITIES), ``lower_face_scale`` and
``eyeball_radius_mm``: the child's proportions), ``[therapist]`` (``offset_mm``: where the
therapist's head is from the rig's point; the rig is only what was measured), ``[led]``
(``period_s``, ``on_s``, ``offset_s``; ``period_s = 0``: the LED lights only when the emulated
event box is told to flash; ``latency_ms`` per sensor, or ``"drawn"``: per seed from fixed
ranges, see ``world.py``), ``[blinks]`` (``rate_per_min``), ``[cue_response]`` (``mode``
react|ignore, ``delay_s``, ``hold_s``); arrays ``[[objects]]`` (``id``, ``shape``
box|cylinder|sphere, ``size_mm``, ``colour`` 0..255, ``position_mm`` [x, y] on the table),
``[[occluders]]`` (``centre_mm``, ``size_mm``: boxes anywhere, e.g. a wall between toys or a
prop held beside a face), ``[[script]]`` fixations in order (``look_at`` = object id, target id,
``"point"`` with ``point_mm``, or ``"ahead"``; ``hold_s``; optional ``head_yaw_deg``,
``head_pitch_deg``, ``eye_yaw_deg``, ``eye_pitch_deg``, ``saccade_s``, and for an object or
target ``offset_deg`` [left, up]: a point that many degrees from its centre as the child sees
it, a near-miss) and ``[[events]]`` (``t_s``, ``kind`` blink|move|leave|return|cue|robot, with
``object``/``to_mm`` for move; ``who``/``target`` and optional ``delay_s``/``react`` (this cue's
own response) for cue; ``yaw_deg``/``pitch_deg``/``offset_mm`` for robot: its head turns to
that yaw (+ its left) and pitch (+ up) from facing the child and moves by ``offset_mm`` from
the rig's point). Every error names the file, the line and the field.
"""

from __future__ import annotations

import logging
import re
import tomllib
from dataclasses import dataclass, field
from importlib import resources
from pathlib import Path
from typing import Any

import numpy as np

from gazetable.core.rig import Rig
from gazetable.drivers.twin.head import EYEBALL_RADIUS_MM, IDENTITIES, TUNING_IDENTITY
from gazetable.drivers.twin.scene import SHAPES

logger = logging.getLogger(__name__)

EVENT_KINDS = ("blink", "move", "leave", "return", "cue", "robot")
SPECIAL_LOOKS = ("point", "ahead")


class ScenarioError(ValueError):
    """A scenario that cannot be used; the message names file, line and field."""


@dataclass(frozen=True, slots=True)
class ObjectSpec:
    object_id: str
    shape: str
    size_mm: np.ndarray
    colour_rgb: np.ndarray
    position_mm: np.ndarray  # x, y, 0 (footprint centre on the table top)
    yaw_deg: float
    index: int


@dataclass(frozen=True, slots=True)
class Fixation:
    look_at: str
    hold_s: float
    point_mm: np.ndarray | None = None
    head_yaw_deg: float | None = None
    head_pitch_deg: float | None = None
    eye_yaw_deg: float = 0.0
    eye_pitch_deg: float = 0.0
    saccade_s: float | None = None
    offset_deg: np.ndarray | None = None  # [left, up] from the object's / target's centre


@dataclass(frozen=True, slots=True)
class Event:
    t_s: float
    kind: str
    object_id: str = ""
    to_mm: np.ndarray | None = None
    who: str = ""
    target: str = ""
    delay_s: float | None = None  # cue: this cue's response delay (default the scenario's)
    reacts: bool | None = None    # cue: whether the child follows it (default: the scenario's mode)
    yaw_deg: float = 0.0          # robot: head yaw (+ its left) and pitch (+ up) from facing the child
    pitch_deg: float = 0.0
    offset_mm: np.ndarray | None = None  # robot: head position from the rig's point (table frame)


@dataclass(frozen=True, slots=True)
class Scenario:
    name: str
    description: str
    duration_s: float
    fps: float
    ipd_mm: float
    child_eye_mm: np.ndarray | None
    objects: tuple[ObjectSpec, ...]
    occluders: tuple[tuple[np.ndarray, np.ndarray], ...]
    script: tuple[Fixation, ...]
    events: tuple[Event, ...]
    led_period_s: float = 4.0
    led_on_s: float = 0.1
    led_offset_s: float = 0.5
    led_latency_ms: dict[str, float] = field(default_factory=dict)
    blink_rate_per_min: float = 12.0
    cue_mode: str = "react"
    cue_delay_s: float = 0.8
    cue_hold_s: float = 2.0
    source: str = ""
    identity: str = TUNING_IDENTITY
    lower_face_scale: float = 1.0
    eyeball_radius_mm: float = EYEBALL_RADIUS_MM
    therapist_offset_mm: np.ndarray = field(default_factory=lambda: np.zeros(3))
    led_latency_drawn: bool = False


class _Ctx:
    """Locates fields in the source text so errors can name the line."""

    def __init__(self, text: str, source: str) -> None:
        self.lines = text.splitlines()
        self.source = source

    def line_of(self, table: str | None, index: int | None, key: str | None) -> int | None:
        start = 0
        if table is not None:
            pat = re.compile(rf"^\s*\[\[\s*{re.escape(table)}\s*\]\]" if index is not None
                             else rf"^\s*\[\s*{re.escape(table)}\s*\]")
            hits = [i for i, ln in enumerate(self.lines) if pat.match(ln)]
            k = index or 0
            if k >= len(hits):
                return None
            start = hits[k]
            if key is None:
                return start + 1
        for i in range(start + (1 if table else 0), len(self.lines)):
            ln = self.lines[i]
            if table is not None and re.match(r"^\s*\[", ln):
                break
            if key and re.match(rf"^\s*{re.escape(key)}\s*=", ln):
                return i + 1
        return start + 1 if table else None

    def fail(self, table: str | None, index: int | None, key: str | None, msg: str) -> ScenarioError:
        where = f"{table}[{index}]" if index is not None else (table or "")
        fld = f"{where}.{key}" if where and key else (key or where)
        line = self.line_of(table, index, key)
        return ScenarioError(f"{self.source}:{line if line else '?'}: field {fld!r}: {msg}")


def _get(ctx: _Ctx, d: dict[str, Any], key: str, kind: type | tuple, *, table: str | None = None,
         index: int | None = None, default: Any = ..., n: int | None = None) -> Any:
    if key not in d:
        if default is ...:
            raise ctx.fail(table, index, key, "missing")
        return default
    v = d[key]
    if n is not None:
        try:
            a = np.asarray(v, dtype=np.float64).reshape(-1)
        except (TypeError, ValueError):
            raise ctx.fail(table, index, key, f"expected {n} numbers, got {v!r}") from None
        if a.size != n or not np.all(np.isfinite(a)):
            raise ctx.fail(table, index, key, f"expected {n} finite numbers, got {v!r}")
        return a
    if kind is float:
        if isinstance(v, bool) or not isinstance(v, (int, float)) or not np.isfinite(v):
            raise ctx.fail(table, index, key, f"expected a number, got {v!r}")
        return float(v)
    if not isinstance(v, kind):
        raise ctx.fail(table, index, key, f"expected {getattr(kind, '__name__', kind)}, got {v!r}")
    return v


def parse_scenario(text: str, *, rig: Rig, source: str = "<scenario>") -> Scenario:
    """Parse and validate a scenario against ``rig`` (targets, table size)."""
    try:
        doc = tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise ScenarioError(f"{source}: malformed TOML: {exc}") from None
    ctx = _Ctx(text, source)
    name = _get(ctx, doc, "name", str)
    duration = _get(ctx, doc, "duration_s", float)
    fps = _get(ctx, doc, "fps", float, default=30.0)
    if duration <= 0 or not 1.0 <= fps <= 120.0:
        raise ctx.fail(None, None, "duration_s" if duration <= 0 else "fps", "out of range")
    child = doc.get("child", {})
    ipd = _get(ctx, child, "ipd_mm", float, table="child", default=55.0)
    if not 45.0 <= ipd <= 75.0:
        raise ctx.fail("child", None, "ipd_mm", f"{ipd} outside 45..75 mm")
    eye = _get(ctx, child, "position_mm", float, table="child", default=None, n=3) if "position_mm" in child else None
    face = _get(ctx, child, "face", str, table="child", default=TUNING_IDENTITY)
    if face not in IDENTITIES:
        raise ctx.fail("child", None, "face", f"{face!r} is not one of {IDENTITIES}")
    lower = _get(ctx, child, "lower_face_scale", float, table="child", default=1.0)
    if not 0.6 <= lower <= 1.2:
        raise ctx.fail("child", None, "lower_face_scale", f"{lower} outside 0.6..1.2")
    eyeball = _get(ctx, child, "eyeball_radius_mm", float, table="child", default=EYEBALL_RADIUS_MM)
    if not 9.5 <= eyeball <= 13.0:
        raise ctx.fail("child", None, "eyeball_radius_mm", f"{eyeball} outside 9.5..13 mm")
    if eye is not None and (eye[2] < 100.0 or np.all(np.abs(eye[:2]) < np.asarray(rig.table_size_mm) / 2.0)):
        raise ctx.fail("child", None, "position_mm", f"{eye.tolist()}: the eyes must be beside the table, "
                       "at least 100 mm above its top")
    ther = _get(ctx, doc.get("therapist", {}), "offset_mm", float, table="therapist", n=3, default=np.zeros(3))
    if np.linalg.norm(ther) > 300:
        raise ctx.fail("therapist", None, "offset_mm", f"{ther.tolist()}: more than 300 mm from the rig's point")
    half = np.asarray(rig.table_size_mm) / 2.0
    objects: list[ObjectSpec] = []
    for i, o in enumerate(doc.get("objects", [])):
        oid = _get(ctx, o, "id", str, table="objects", index=i)
        if oid in rig.targets or oid in SPECIAL_LOOKS or any(x.object_id == oid for x in objects):
            raise ctx.fail("objects", i, "id", f"{oid!r} duplicates a target/object id or a reserved word")
        shape = _get(ctx, o, "shape", str, table="objects", index=i)
        if shape not in SHAPES:
            raise ctx.fail("objects", i, "shape", f"{shape!r} is not one of {SHAPES}")
        size = _get(ctx, o, "size_mm", float, table="objects", index=i, n=3)
        if np.any(size <= 0) or np.any(size > 600):
            raise ctx.fail("objects", i, "size_mm", f"{size.tolist()} outside (0, 600] mm")
        colour = _get(ctx, o, "colour", float, table="objects", index=i, n=3, default=np.array([180.0, 60, 60]))
        pos = _get(ctx, o, "position_mm", float, table="objects", index=i, n=2)
        if np.any(np.abs(pos) > half):
            raise ctx.fail("objects", i, "position_mm", f"{pos.tolist()} is outside the {rig.table_size_mm} mm table")
        objects.append(ObjectSpec(oid, shape, size, np.clip(colour, 0, 255) / 255.0, np.array([pos[0], pos[1], 0.0]),
                                  _get(ctx, o, "yaw_deg", float, table="objects", index=i, default=0.0), i))
    ids = {o.object_id for o in objects}
    occluders = []
    for i, o in enumerate(doc.get("occluders", [])):
        size = _get(ctx, o, "size_mm", float, table="occluders", index=i, n=3)
        if np.any(size <= 0):
            raise ctx.fail("occluders", i, "size_mm", f"{size.tolist()} must be > 0")
        occluders.append((_get(ctx, o, "centre_mm", float, table="occluders", index=i, n=3), size))
    script: list[Fixation] = []
    for i, f in enumerate(doc.get("script", [])):
        look = _get(ctx, f, "look_at", str, table="script", index=i)
        if look not in ids and look not in rig.targets and look not in SPECIAL_LOOKS:
            raise ctx.fail("script", i, "look_at", f"unknown object or target {look!r} "
                           f"(objects {sorted(ids)}, targets {sorted(rig.targets)}, or {SPECIAL_LOOKS})")
        point = _get(ctx, f, "point_mm", float, table="script", index=i, n=3) if look == "point" else None
        hold = _get(ctx, f, "hold_s", float, table="script", index=i)
        if hold <= 0:
            raise ctx.fail("script", i, "hold_s", "must be > 0")
        opt = {k: _get(ctx, f, k, float, table="script", index=i, default=None)
               for k in ("head_yaw_deg", "head_pitch_deg", "saccade_s")}
        for k in ("head_yaw_deg", "head_pitch_deg"):
            if opt[k] is not None and abs(opt[k]) > 90:
                raise ctx.fail("script", i, k, f"{opt[k]} outside -90..90 deg")
        off = _get(ctx, f, "offset_deg", float, table="script", index=i, n=2) if "offset_deg" in f else None
        if off is not None and (look in SPECIAL_LOOKS or np.any(np.abs(off) > 45)):
            raise ctx.fail("script", i, "offset_deg", "needs an object or target to look beside, within 45 deg")
        script.append(Fixation(look, hold, point, opt["head_yaw_deg"], opt["head_pitch_deg"],
                               _get(ctx, f, "eye_yaw_deg", float, table="script", index=i, default=0.0),
                               _get(ctx, f, "eye_pitch_deg", float, table="script", index=i, default=0.0),
                               opt["saccade_s"], off))
    if not script:
        raise ctx.fail("script", None, None, "a scenario needs at least one [[script]] fixation")
    events: list[Event] = []
    for i, e in enumerate(doc.get("events", [])):
        t = _get(ctx, e, "t_s", float, table="events", index=i)
        if not 0.0 <= t <= duration:
            raise ctx.fail("events", i, "t_s", f"{t} outside the scenario's 0..{duration} s")
        kind = _get(ctx, e, "kind", str, table="events", index=i)
        if kind not in EVENT_KINDS:
            raise ctx.fail("events", i, "kind", f"{kind!r} is not one of {EVENT_KINDS}")
        ev = Event(t, kind)
        if kind == "move":
            obj = _get(ctx, e, "object", str, table="events", index=i)
            if obj not in ids:
                raise ctx.fail("events", i, "object", f"unknown object {obj!r} (objects {sorted(ids)})")
            to = _get(ctx, e, "to_mm", float, table="events", index=i, n=2)
            if np.any(np.abs(to) > half):
                raise ctx.fail("events", i, "to_mm", f"{to.tolist()} is outside the {rig.table_size_mm} mm table")
            ev = Event(t, kind, object_id=obj, to_mm=np.array([to[0], to[1], 0.0]))
        elif kind == "cue":
            who = _get(ctx, e, "who", str, table="events", index=i, default="robot")
            tgt = _get(ctx, e, "target", str, table="events", index=i)
            if tgt not in ids and tgt not in rig.targets:
                raise ctx.fail("events", i, "target", f"unknown object or target {tgt!r}")
            delay = _get(ctx, e, "delay_s", float, table="events", index=i, default=None)
            if delay is not None and not 0.0 <= delay <= 10.0:
                raise ctx.fail("events", i, "delay_s", f"{delay} outside 0..10 s")
            ev = Event(t, kind, who=who, target=tgt, delay_s=delay,
                       reacts=_get(ctx, e, "react", bool, table="events", index=i, default=None))
        elif kind == "robot":
            if "robot" not in rig.targets:
                raise ctx.fail("events", i, "kind", "a robot event needs a rig with a robot target")
            yaw, pitch = (_get(ctx, e, k, float, table="events", index=i, default=0.0) for k in ("yaw_deg", "pitch_deg"))
            if abs(yaw) > 90 or abs(pitch) > 60:
                raise ctx.fail("events", i, "yaw_deg" if abs(yaw) > 90 else "pitch_deg", "outside yaw -90..90, pitch -60..60 deg")
            off = _get(ctx, e, "offset_mm", float, table="events", index=i, n=3, default=np.zeros(3))
            if np.linalg.norm(off) > 400:
                raise ctx.fail("events", i, "offset_mm", f"{off.tolist()}: more than 400 mm from the rig's point")
            ev = Event(t, kind, yaw_deg=yaw, pitch_deg=pitch, offset_mm=off)
        events.append(ev)
    led = doc.get("led", {})
    lat = led.get("latency_ms", {})
    drawn = lat == "drawn"
    if drawn:
        lat = {}
    elif not isinstance(lat, dict):
        raise ctx.fail("led", None, "latency_ms", f"expected a table of sensor = ms or \"drawn\", got {lat!r}")
    if _get(ctx, led, "period_s", float, table="led", default=4.0) < 0:
        raise ctx.fail("led", None, "period_s", "must be >= 0 (0: only commanded flashes)")
    for sid in lat:
        if sid not in rig.sensors:
            raise ctx.fail("led", None, "latency_ms", f"unknown sensor {sid!r} (rig has {sorted(rig.sensors)})")
    cue = doc.get("cue_response", {})
    mode = _get(ctx, cue, "mode", str, table="cue_response", default="react")
    if mode not in ("react", "ignore"):
        raise ctx.fail("cue_response", None, "mode", f"{mode!r} is not react or ignore")
    return Scenario(
        name, str(doc.get("description", "")), duration, fps, ipd, eye, tuple(objects), tuple(occluders),
        tuple(script), tuple(sorted(events, key=lambda e: e.t_s)),
        _get(ctx, led, "period_s", float, table="led", default=4.0), _get(ctx, led, "on_s", float, table="led", default=0.1),
        _get(ctx, led, "offset_s", float, table="led", default=0.5),
        {k: float(v) for k, v in lat.items()},
        _get(ctx, doc.get("blinks", {}), "rate_per_min", float, table="blinks", default=12.0),
        mode, _get(ctx, cue, "delay_s", float, table="cue_response", default=0.8),
        _get(ctx, cue, "hold_s", float, table="cue_response", default=2.0), source, face, lower, eyeball, ther, drawn)


def scenario_names() -> list[str]:
    """Names of the scenarios shipped with the package."""
    d = resources.files("gazetable.drivers.twin") / "scenarios"
    return sorted(p.name[:-5] for p in d.iterdir() if p.name.endswith(".toml"))


def load_scenario(name_or_path: str | Path, *, rig: Rig) -> Scenario:
    """A shipped scenario by name (``gaze_eval``) or a TOML file by path."""
    p = Path(name_or_path)
    if p.suffix == ".toml" or p.exists():
        if not p.is_file():
            raise ScenarioError(f"scenario file {p} does not exist")
        return parse_scenario(p.read_text(encoding="utf-8"), rig=rig, source=str(p))
    f = resources.files("gazetable.drivers.twin") / "scenarios" / f"{name_or_path}.toml"
    if not f.is_file():
        raise ScenarioError(f"no scenario named {name_or_path!r}; shipped: {scenario_names()}")
    return parse_scenario(f.read_text(encoding="utf-8"), rig=rig, source=f"scenarios/{name_or_path}.toml")
