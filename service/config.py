"""The service configuration: one TOML file validated by pydantic models.

Every model forbids unknown keys (a typo must not silently fall back to a default) and every
field has a description (shown by ``gazetable config check``). With no file, the embedded
default runs the synthetic twin on the default rig. Relative paths are resolved against the
config file's folder so a config can travel with its rig.
"""

from __future__ import annotations

import ipaddress
import logging
import re
import ssl
import tomllib
from pathlib import Path
from typing import Any, Literal

from pydantic import BaseModel, ConfigDict, Field, ValidationError, model_validator

from gazetable.core.models import default_data_dir
from gazetable.core.rig import Rig, RigError, SensorRole, default_rig, load_rig

logger = logging.getLogger(__name__)

DeviceKind = Literal["webcam", "oak", "replay", "twin"]
ZenohMode = Literal["peer", "client", "router"]
DEFAULT_ZENOH_LISTEN = "tcp/127.0.0.1:7447"
TWIN_EVENTBOX = "twin"  # eventbox.url of the twin's emulated box


class ConfigError(ValueError):
    """A config that cannot be used; ``errors`` lists one line per problem (field path, line)."""

    def __init__(self, source: str, errors: list[str]) -> None:
        self.source = source
        self.errors = errors
        super().__init__(f"{source}: invalid config:\n  " + "\n  ".join(errors))


class _Model(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True)


class StreamConfig(_Model):
    """One sensor stream of a device."""

    sensor_id: str = Field(min_length=1, pattern=r"^[A-Za-z0-9_\-]+$",
                           description="Sensor id; must match a sensor of the rig file.")
    role: SensorRole = Field(description="What the stream is for: face_cam, child_depth or table_depth.")
    width: int = Field(gt=0, le=8192, description="Requested image width in pixels.")
    height: int = Field(gt=0, le=8192, description="Requested image height in pixels.")
    fps: float = Field(gt=0, le=240, description="Requested frame rate in frames per second.")


class DeviceConfig(_Model):
    """One device: a webcam, an OAK depth unit, a recorded session or the twin."""

    kind: DeviceKind = Field(description="Driver: webcam, oak, replay or twin.")
    name: str = Field(default="", description="Device id used in logs and health (defaults to kind + index).")
    path: str | None = Field(default=None, description="Webcam: /dev/v4l/by-id path, index or video file/URL.")
    mxid: str | None = Field(default=None, description="OAK: the device's MXID (serial number).")
    file: Path | None = Field(default=None, description="Replay: the recorded session folder.")
    realtime: bool = Field(default=True, description="Replay/twin: play at real timing (false: as fast as possible).")
    loop: bool | None = Field(default=None, description="Replay/twin: start again at the end (default: twin yes, replay no).")
    scenario: str | None = Field(default=None, description="Twin: scenario name (None: the twin's default).")
    seed: int = Field(default=0, ge=0, description="Twin: random seed of the scene.")
    streams: list[StreamConfig] = Field(
        default_factory=list,
        description="Streams of this device; twin and replay may leave it empty (all the rig's / recorded sensors).")

    @model_validator(mode="after")
    def _kind_fields(self) -> "DeviceConfig":
        need = {"webcam": "path", "oak": "mxid", "replay": "file"}.get(self.kind)
        if need and getattr(self, need) in (None, ""):
            raise ValueError(f"a {self.kind} device needs `{need}`")
        if self.kind in ("webcam", "oak") and not self.streams:
            raise ValueError(f"a {self.kind} device needs at least one entry in `streams`")
        if self.kind in ("webcam", "oak") and len(self.streams) != 1:
            raise ValueError(f"a {self.kind} device has exactly one stream (an OAK's colour and depth are one)")
        return self


class ZenohConfig(_Model):
    """The Zenoh session of the daemon (robot and clients subscribe here)."""

    mode: ZenohMode = Field(default="peer", description="Zenoh mode: peer, client or router.")
    listen: list[str] = Field(default_factory=lambda: [DEFAULT_ZENOH_LISTEN],
                              description="Endpoints to listen on, e.g. tcp/127.0.0.1:7447.")
    connect: list[str] = Field(default_factory=list, description="Endpoints to connect to (a clinic router).")
    multicast_scouting: bool = Field(default=False, description="Multicast scouting; off so nothing broadcasts.")

    @model_validator(mode="after")
    def _endpoints(self) -> "ZenohConfig":
        for ep in (*self.listen, *self.connect):
            if not re.fullmatch(r"(tcp|udp|tls|quic|ws|unixsock-stream)/\S+", ep):
                raise ValueError(f"endpoint {ep!r} is not of the form proto/address:port")
        if self.mode == "client" and not self.connect:
            raise ValueError("client mode needs at least one `connect` endpoint")
        return self


class WebConfig(_Model):
    """The REST API and dashboard server."""

    host: str = Field(default="127.0.0.1", description="Bind address (loopback unless the room network needs it).")
    port: int = Field(default=8080, ge=1, le=65535, description="TCP port of the web server.")
    tls_cert: Path | None = Field(default=None, description="PEM certificate (chain) to serve HTTPS with.")
    tls_key: Path | None = Field(default=None, description="PEM private key of tls_cert.")
    behind_proxy: bool = Field(default=False, description="A TLS-terminating reverse proxy (nginx) sits in front: "
                               "trust its X-Forwarded-For/-Proto and set Secure cookies.")
    trusted_proxies: list[str] = Field(default_factory=lambda: ["127.0.0.1"], min_length=1,
                                       description="Addresses (or networks) of that proxy; forwarded headers "
                                       "from anyone else are ignored.")

    @model_validator(mode="after")
    def _tls(self) -> "WebConfig":
        if (self.tls_cert is None) != (self.tls_key is None):
            raise ValueError("tls_cert and tls_key go together: set both or neither")
        for entry in self.trusted_proxies:
            try:
                ipaddress.ip_network(entry, strict=False)
            except ValueError:
                raise ValueError(f"trusted_proxies: {entry!r} is not an IP address or network") from None
        if not is_loopback(self.host) and self.tls_cert is None and not self.behind_proxy:
            raise ValueError(f"host {self.host!r} is not loopback, so logins would cross the network in clear "
                             "text: set tls_cert and tls_key, or behind_proxy = true when a TLS reverse "
                             "proxy sits in front (docs/OPERATIONS.md)")
        return self


def is_loopback(host: str) -> bool:
    """``localhost`` or a loopback address (127.0.0.0/8, ::1)."""
    if host == "localhost":
        return True
    try:
        return ipaddress.ip_address(host.strip("[]")).is_loopback
    except ValueError:
        return False


class SessionOptions(_Model):
    """What a session may store and who it belongs to."""

    allow_video: bool = Field(default=False, description="Allow camera thumbnails in the dashboard.")
    child_code: str | None = Field(default=None, pattern=r"^[A-Za-z0-9_\-]{1,32}$",
                                   description="Pseudonymous child code of the session (no names).")


class EventBoxConfig(_Model):
    """The serial event box on the table (buttons/pedal for trial markers, LED for sync flashes)."""

    url: str = Field(description="Serial port or pyserial URL, e.g. /dev/gazetable-eventbox or loop://; "
                                 "`twin`: the twin's emulated box on a socat pty pair (needs a twin device).")
    baudrate: int = Field(default=115200, ge=1200, le=4_000_000, description="Serial speed in baud.")


class Config(_Model):
    """The whole service configuration."""

    table_id: str = Field(default="table1", pattern=r"^[A-Za-z0-9_\-]{1,64}$",
                          description="This table's id (Zenoh keys gazetable/<table_id>/...).")
    data_dir: Path = Field(default_factory=default_data_dir, description="Folder of the database, models and locks.")
    rig: Path | None = Field(default=None, description="Rig file (None: the embedded default rig).")
    devices: list[DeviceConfig] = Field(
        default_factory=lambda: [DeviceConfig(kind="twin", name="twin")], min_length=1,
        description="The devices to capture from.")
    zenoh: ZenohConfig = Field(default_factory=ZenohConfig, description="Zenoh session settings.")
    web: WebConfig = Field(default_factory=WebConfig, description="Web server settings.")
    session: SessionOptions = Field(default_factory=SessionOptions, description="Session options.")
    eventbox: EventBoxConfig | None = Field(default=None, description="The serial event box (None: not fitted).")

    @model_validator(mode="after")
    def _unique(self) -> "Config":
        seen: dict[str, int] = {}
        for i, d in enumerate(self.devices):
            for s in d.streams:
                if s.sensor_id in seen:
                    raise ValueError(f"sensor {s.sensor_id!r} is configured twice (devices {seen[s.sensor_id]} and {i})")
                seen[s.sensor_id] = i
        if self.eventbox is not None and self.eventbox.url == TWIN_EVENTBOX and not any(
                d.kind == "twin" for d in self.devices):
            raise ValueError(f"eventbox.url = {TWIN_EVENTBOX!r} emulates the twin's box: it needs a twin device")
        return self

    def sensor_ids(self) -> list[str]:
        """Sensor ids named by the devices' streams (twin/replay with no streams add none)."""
        return [s.sensor_id for d in self.devices for s in d.streams]

    def device_name(self, index: int) -> str:
        d = self.devices[index]
        return d.name or f"{d.kind}{index}"

    def load_rig(self) -> Rig:
        """The rig this config names (or the default), checked to hold every configured sensor."""
        rig = load_rig(self.rig) if self.rig is not None else default_rig()
        rig.require(self.sensor_ids())
        return rig


# ---- TOML line lookup: pydantic's error locations -> the line of the offending key -----------

_HEADER = re.compile(r"^\s*(\[\[?)\s*([^\]]+?)\s*\]\]?\s*(#.*)?$")
_KEY = re.compile(r"^\s*([A-Za-z0-9_\-\.\"']+)\s*=")


def _key_lines(text: str) -> dict[tuple[Any, ...], int]:
    """Map key paths (``("devices", 0, "streams", 1, "fps")``) to 1-based line numbers."""
    lines: dict[tuple[Any, ...], int] = {}
    counters: dict[tuple[Any, ...], int] = {}
    current: tuple[Any, ...] = ()
    for no, line in enumerate(text.splitlines(), start=1):
        m = _HEADER.match(line)
        if m:
            parts = tuple(p.strip().strip('"\'') for p in m.group(2).split("."))
            # Resolve array-of-table parents to their latest index ([[devices]] then [[devices.streams]]).
            resolved: tuple[Any, ...] = ()
            for p in parts[:-1]:
                resolved += (p,)
                if resolved in counters:
                    resolved += (counters[resolved],)
            resolved += (parts[-1],)
            if m.group(1) == "[[":
                counters[resolved] = counters.get(resolved, -1) + 1
                for k in [k for k in counters if k[:len(resolved) + 1] == resolved + (counters[resolved] - 1,)]:
                    del counters[k]  # a new parent element restarts its children's counters
                lines.setdefault(resolved, no)
                resolved += (counters[resolved],)
            current = resolved
            lines[current] = no
            continue
        m = _KEY.match(line)
        if m:
            key = tuple(p.strip().strip('"\'') for p in m.group(1).split("."))
            lines[current + key] = no
    return lines


def _line_of(loc: tuple[Any, ...], lines: dict[tuple[Any, ...], int]) -> int | None:
    for n in range(len(loc), 0, -1):
        if loc[:n] in lines:
            return lines[loc[:n]]
    return None


def _format_errors(exc: ValidationError, text: str) -> list[str]:
    lines = _key_lines(text)
    out = []
    for e in exc.errors():
        loc = tuple(x for x in e["loc"] if not (isinstance(x, str) and x.startswith("function-")))
        path = ".".join(f"[{x}]" if isinstance(x, int) else str(x) for x in loc).replace(".[", "[") or "<top>"
        line = _line_of(loc, lines)
        msg = e["msg"].removeprefix("Value error, ")
        out.append(f"{path}: {msg}" + (f" (line {line})" if line else ""))
    return out


def _resolve_paths(data: dict[str, Any], base: Path) -> None:
    def fix(v: Any) -> Any:
        return str(base / v) if isinstance(v, str) and v and not Path(v).is_absolute() else v
    for key in ("data_dir", "rig"):
        if key in data:
            data[key] = fix(data[key])
    for dev in data.get("devices", []) if isinstance(data.get("devices"), list) else []:
        if isinstance(dev, dict) and "file" in dev:
            dev["file"] = fix(dev["file"])
    web = data.get("web")
    if isinstance(web, dict):
        for key in ("tls_cert", "tls_key"):
            if key in web:
                web[key] = fix(web[key])


def _parse(path: Path) -> tuple[Config | None, list[str]]:
    try:
        text = path.read_text(encoding="utf-8")
    except (OSError, UnicodeDecodeError) as exc:
        return None, [f"cannot read config file: {getattr(exc, 'strerror', None) or exc}"]
    try:
        data = tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        return None, [f"not valid TOML: {exc}"]
    _resolve_paths(data, path.parent)
    try:
        return Config.model_validate(data), []
    except ValidationError as exc:
        return None, _format_errors(exc, text)


def tls_problem(web: WebConfig) -> str | None:
    """Why ``web.tls_cert``/``tls_key`` cannot serve HTTPS (unreadable, not PEM, key not the
    certificate's), or ``None``."""
    if web.tls_cert is None or web.tls_key is None:
        return None
    try:
        ssl.create_default_context(ssl.Purpose.CLIENT_AUTH).load_cert_chain(str(web.tls_cert), str(web.tls_key))
    except OSError as exc:  # ssl.SSLError is an OSError too
        what = getattr(exc, "strerror", None) or getattr(exc, "reason", None) or exc
        return f"web.tls_cert/tls_key: cannot load {web.tls_cert} with {web.tls_key}: {what}"
    return None


def check_config(path: str | Path) -> list[str]:
    """Every problem of a config file, one line each with the field path and TOML line.

    Beyond the schema this loads the rig the config names and checks it holds every
    configured sensor, and loads the TLS certificate and key, since a mismatch would only show
    at start-up otherwise.
    """
    p = Path(path)
    cfg, errors = _parse(p)
    if cfg is None:
        return errors
    try:
        cfg.load_rig()
    except RigError as exc:
        text = p.read_text(encoding="utf-8")
        line = _key_lines(text).get(("rig",))
        errors.append(f"rig: {exc}" + (f" (line {line})" if line else ""))
    tls = tls_problem(cfg.web)
    if tls is not None:
        line = _key_lines(p.read_text(encoding="utf-8")).get(("web", "tls_cert"))
        errors.append(tls + (f" (line {line})" if line else ""))
    return errors


def load_config(path: str | Path | None = None) -> Config:
    """The config in ``path`` (or the embedded twin default); :class:`ConfigError` lists problems."""
    if path is None:
        logger.info("no config file given: using the embedded default (twin on the default rig)")
        return Config()
    p = Path(path)
    cfg, errors = _parse(p)
    if cfg is None:
        raise ConfigError(str(p), errors)
    return cfg
