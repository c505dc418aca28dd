"""Bus configuration and the key expressions of one table (DESIGN.md, "Zenoh key expressions").

The daemon opens exactly one Zenoh session; its mode and endpoints come from here. Multicast
scouting is off by default because a therapy room network is shared with other devices and a
table must only talk to the peers and routers it was told about.
"""

from __future__ import annotations

import json
import logging
import re
from dataclasses import dataclass, field
from typing import Any

import zenoh

from gazetable.service.config import ZenohMode

logger = logging.getLogger(__name__)

DEFAULT_LISTEN = "tcp/127.0.0.1:7447"
_TABLE_RE = re.compile(r"^[A-Za-z0-9_-]{1,64}$")
_ENDPOINT_RE = re.compile(r"^(tcp|udp|tls|quic|ws|unixsock-stream)/\S+$")


class BusConfigError(ValueError):
    """A bus setting that cannot work; the text names the field."""


@dataclass(frozen=True, slots=True)
class TlsFiles:
    """This node's certificate and key (PEM) and the clinic CA that signs every peer's."""

    ca: str
    cert: str
    key: str


def tls_json5(tls: TlsFiles) -> dict[str, str]:
    """Zenoh settings for mutual TLS with ``tls``: the same certificate on both sides of a link,
    a peer's certificate required and checked against the CA, links closed when it expires."""
    return {"transport/link/tls/root_ca_certificate": json.dumps(tls.ca),
            "transport/link/tls/listen_certificate": json.dumps(tls.cert),
            "transport/link/tls/listen_private_key": json.dumps(tls.key),
            "transport/link/tls/connect_certificate": json.dumps(tls.cert),
            "transport/link/tls/connect_private_key": json.dumps(tls.key),
            "transport/link/tls/enable_mtls": "true",
            "transport/link/tls/close_link_on_expiration": "true"}


@dataclass(frozen=True, slots=True)
class BusConfig:
    """How the daemon's Zenoh session is opened.

    ``table_id`` becomes ``<table>`` in every key; ``listen``/``connect`` are Zenoh endpoints
    (``tcp/127.0.0.1:7447``); ``multicast_scouting`` stays off unless a site asks for it.
    """

    table_id: str = "table1"
    mode: ZenohMode = "peer"
    listen: tuple[str, ...] = (DEFAULT_LISTEN,)
    connect: tuple[str, ...] = ()
    multicast_scouting: bool = False
    extra_json5: dict[str, str] = field(default_factory=dict)
    tls: TlsFiles | None = None

    def __post_init__(self) -> None:
        if not _TABLE_RE.match(self.table_id):
            raise BusConfigError(
                f"bus.table_id: {self.table_id!r} must be 1-64 letters, digits, '-' or '_'")
        if self.mode not in ("peer", "client", "router"):
            raise BusConfigError(f"bus.mode: {self.mode!r} is not one of peer, client, router")
        for name in ("listen", "connect"):
            for ep in getattr(self, name):
                if not isinstance(ep, str) or not _ENDPOINT_RE.match(ep):
                    raise BusConfigError(f"bus.{name}: {ep!r} is not a Zenoh endpoint "
                                         "like tcp/127.0.0.1:7447")
        if self.mode == "client" and not self.connect:
            raise BusConfigError("bus.connect: client mode needs at least one router endpoint")
        if self.tls is None and any(ep.startswith(("tls/", "quic/")) for ep in (*self.listen, *self.connect)):
            raise BusConfigError("bus.tls: a tls/quic endpoint needs the CA, certificate and key")


def bus_config_from(table_id: str, zenoh_settings: Any) -> BusConfig:
    """A :class:`BusConfig` from the service config's ``zenoh`` section (any object with
    ``mode``, ``listen``, ``connect``, ``multicast_scouting`` and ``tls``: None or ``ca``,
    ``cert``, ``key``)."""
    t = getattr(zenoh_settings, "tls", None)
    return BusConfig(table_id=table_id, mode=zenoh_settings.mode,
                     listen=tuple(zenoh_settings.listen), connect=tuple(zenoh_settings.connect),
                     multicast_scouting=bool(zenoh_settings.multicast_scouting),
                     tls=None if t is None else TlsFiles(ca=str(t.ca), cert=str(t.cert), key=str(t.key)))


def zenoh_config(cfg: BusConfig) -> zenoh.Config:
    """The ``zenoh.Config`` for ``cfg`` (explicit endpoints, scouting as configured)."""
    conf = zenoh.Config()
    conf.insert_json5("mode", json.dumps(cfg.mode))
    # A client does not listen; peers and routers do.
    if cfg.mode != "client":
        conf.insert_json5("listen/endpoints", json.dumps(list(cfg.listen)))
    conf.insert_json5("connect/endpoints", json.dumps(list(cfg.connect)))
    conf.insert_json5("scouting/multicast/enabled", json.dumps(cfg.multicast_scouting))
    for key, value in ({} if cfg.tls is None else tls_json5(cfg.tls)).items():
        conf.insert_json5(key, value)
    for key, value in cfg.extra_json5.items():
        try:
            conf.insert_json5(key, value)
        except Exception as exc:  # zenoh raises ZError with its own text
            raise BusConfigError(f"bus.extra_json5.{key}: {exc}") from exc
    return conf


def client_config(connect: list[str] | tuple[str, ...], *,
                  mode: ZenohMode = "client", tls: TlsFiles | None = None) -> zenoh.Config:
    """A config for a tool (``gazetable listen``, tests) that only connects to ``connect``
    (with ``tls``: presenting that certificate)."""
    conf = zenoh.Config()
    conf.insert_json5("mode", json.dumps(mode))
    conf.insert_json5("connect/endpoints", json.dumps(list(connect)))
    if mode != "client":
        conf.insert_json5("listen/endpoints", "[]")
    conf.insert_json5("scouting/multicast/enabled", "false")
    for key, value in ({} if tls is None else tls_json5(tls)).items():
        conf.insert_json5(key, value)
    return conf


@dataclass(frozen=True, slots=True)
class TableKeys:
    """Every key expression of one table."""

    table_id: str

    @property
    def prefix(self) -> str:
        return f"gazetable/{self.table_id}"

    @property
    def gaze(self) -> str:
        return f"{self.prefix}/gaze"

    @property
    def attention(self) -> str:
        return f"{self.prefix}/attention"

    @property
    def episodes(self) -> str:
        return f"{self.prefix}/episodes"

    @property
    def objects(self) -> str:
        return f"{self.prefix}/objects"

    def health(self, sensor_id: str) -> str:
        if not _TABLE_RE.match(sensor_id):
            raise BusConfigError(f"health key: sensor id {sensor_id!r} is not key-safe")
        return f"{self.prefix}/health/{sensor_id}"

    @property
    def alive(self) -> str:
        return f"{self.prefix}/alive"

    @property
    def state(self) -> str:
        return f"{self.prefix}/state"

    @property
    def session(self) -> str:
        return f"{self.prefix}/session"

    @property
    def cue(self) -> str:
        return f"{self.prefix}/cue"

    @property
    def marker(self) -> str:
        return f"{self.prefix}/marker"

    @property
    def robot_pose(self) -> str:
        return f"{self.prefix}/robot/pose"
