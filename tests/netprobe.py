"""A process's listening sockets, read from its own process table, and viser handshakes on them.

For the security tests and bench/security.py (benches put the checkout's root on ``sys.path``).
A socket belongs to the process when ``/proc/<pid>/fd`` holds its inode; ``/proc/<pid>/net/*``
lists every socket of the network namespace, so the inode is what ties a row to the process.
"""

from __future__ import annotations

import asyncio
import os
import socket
from dataclasses import dataclass
from typing import Any

import msgspec
import viser
import websockets
import zstandard

VISER_SUBPROTOCOL = f"viser-v{viser.__version__}"
_TCP_LISTEN = "0A"
_UNIX_ACCEPTCON = 0x00010000
_UNIX_STREAM = 1


@dataclass(frozen=True, slots=True)
class Listener:
    """One listening socket: ``tcp``/``tcp6`` with host and port, or ``unix`` with a path."""

    kind: str
    host: str
    port: int
    path: str = ""

    def __str__(self) -> str:
        return f"unix:{self.path}" if self.kind == "unix" else f"{self.kind}:{self.host}:{self.port}"


def _socket_inodes(pid: int) -> set[int]:
    inodes = set()
    for fd in os.listdir(f"/proc/{pid}/fd"):
        try:
            link = os.readlink(f"/proc/{pid}/fd/{fd}")
        except OSError:  # closed meanwhile
            continue
        if link.startswith("socket:["):
            inodes.add(int(link[8:-1]))
    return inodes


def _tcp_host(hex_addr: str, family: str) -> str:
    raw = bytes.fromhex(hex_addr)
    if family == "tcp":
        return socket.inet_ntop(socket.AF_INET, raw[::-1])
    # tcp6: four 32-bit words, each in host (little-endian) order
    return socket.inet_ntop(socket.AF_INET6, b"".join(raw[i:i + 4][::-1] for i in range(0, 16, 4)))


def listening_sockets(pid: int) -> list[Listener]:
    """Every TCP (v4, v6) and Unix stream socket ``pid`` listens on."""
    mine = _socket_inodes(pid)
    found: list[Listener] = []
    for family in ("tcp", "tcp6"):
        try:
            lines = open(f"/proc/{pid}/net/{family}").read().splitlines()[1:]
        except FileNotFoundError:
            continue
        for line in lines:
            f = line.split()
            if f[3] == _TCP_LISTEN and int(f[9]) in mine:
                addr, port = f[1].split(":")
                found.append(Listener(family, _tcp_host(addr, family), int(port, 16)))
    for line in open(f"/proc/{pid}/net/unix").read().splitlines()[1:]:
        f = line.split()
        if (len(f) >= 7 and int(f[6]) in mine and int(f[3], 16) & _UNIX_ACCEPTCON
                and int(f[4], 16) == _UNIX_STREAM):
            found.append(Listener("unix", "", 0, f[7] if len(f) > 7 else ""))
    return found


async def handshake_bytes(target: Listener, *, seconds: float, origin: str | None = None,
                          headers: dict[str, str] | None = None, send: tuple[bytes, ...] = (),
                          path: str = "/") -> int:
    """Bytes a viser WebSocket handshake on ``target`` (at ``path``) receives in ``seconds`` (0 when
    refused). ``send`` is written once the socket opens (e.g. camera and panel messages)."""
    host = f"[{target.host}]" if target.kind == "tcp6" else target.host
    uri = f"ws://localhost{path}" if target.kind == "unix" else f"ws://{host}:{target.port}{path}"
    kwargs: dict[str, Any] = dict(subprotocols=[VISER_SUBPROTOCOL], origin=origin, additional_headers=headers,
                                  open_timeout=seconds, max_size=None)
    got = 0
    try:
        if target.kind == "unix":
            if not target.path or target.path.startswith("@"):
                return 0  # an abstract or unnamed socket: nothing to dial by path
            ctx = websockets.unix_connect(target.path, uri, **kwargs)
        else:
            ctx = websockets.connect(uri, **kwargs)
        async with ctx as ws:
            for frame in send:
                await ws.send(frame)
            loop = asyncio.get_running_loop()
            deadline = loop.time() + seconds
            while (left := deadline - loop.time()) > 0:
                try:
                    msg = await asyncio.wait_for(ws.recv(), left)
                except asyncio.TimeoutError:
                    break
                got += len(msg)
    except (OSError, asyncio.TimeoutError, websockets.exceptions.WebSocketException):
        pass  # refused, closed or not a WebSocket server at all: whatever arrived is counted
    return got


def decode_viser_frame(frame: bytes) -> list[dict[str, Any]]:
    """The messages of one viser server frame (zstd-compressed msgpack after a 16-byte header)."""
    size = int.from_bytes(frame[8:16], "little")
    inner = zstandard.ZstdDecompressor().decompress(frame[16:16 + size])
    return list(msgspec.msgpack.decode(inner)["messages"])


def viser_message(kind: str, **fields: Any) -> bytes:
    """One client message as viser's browser client encodes it."""
    return msgspec.msgpack.encode({"type": kind, **fields})


def camera_message() -> bytes:
    """The camera report that makes viser count a client as connected."""
    return viser_message("ViewerCameraMessage", wxyz=(1.0, 0.0, 0.0, 0.0), position=(0.0, 0.0, 2.0), fov=1.0,
                         near=0.01, far=100.0, image_height=480, image_width=640, look_at=(0.0, 0.0, 0.0),
                         up_direction=(0.0, 0.0, 1.0))


# Path parameters for calling every route of the OpenAPI document without touching real data.
DUMMY_PARAMS = {"session_id": "999999", "code": "ZZ_NOBODY", "object_id": "no_such_object", "name": "no_such_user"}
NEVER_SWEPT = {("POST", "/login"), ("POST", "/logout")}  # they would end the sweeping client's login


def operations(openapi: dict[str, Any]) -> list[tuple[str, str, tuple[str, ...]]]:
    """``(METHOD, path, tags)`` of every operation the API documents."""
    return [(method.upper(), path, tuple(op.get("tags", ())))
            for path, item in openapi["paths"].items() for method, op in item.items()]


def call_with_dummies(client: Any, method: str, path: str) -> Any:
    """One request to ``path`` with harmless parameters and an empty JSON body (so writes are 422s)."""
    url = path.format(**{k: v for k, v in DUMMY_PARAMS.items() if "{" + k + "}" in path})
    body = {"json": {}} if method in ("POST", "PUT", "PATCH") else {}
    return client.request(method, url, **body)
