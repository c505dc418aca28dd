"""Probes of a running ``gazetable demo`` from outside, for the security tests and bench/security.py.

Its listening sockets come from its own process table: a socket belongs to the process when
``/proc/<pid>/fd`` holds its inode (``/proc/<pid>/net/*`` lists every socket of the network
namespace, so the inode is what ties a row to the process). Then viser handshakes on them, a
burst of wrong logins, and every documented route called as a therapist. Benches put the
checkout's root on ``sys.path`` to import this.
"""

from __future__ import annotations

import asyncio
import contextlib
import os
import re
import socket
import subprocess
import sys
import types
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import httpx
import msgspec
import viser
import websockets
import zstandard

from tests.procs import Output, child_env, free_port, running, stop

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
    received: list[bytes | str] = []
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
            await _collect(ws, seconds, into=received)
    except (OSError, asyncio.TimeoutError, websockets.exceptions.WebSocketException):
        pass  # refused, closed or not a WebSocket server at all: whatever arrived is counted
    return sum(len(m) for m in received)


async def _collect(ws: Any, seconds: float, *, into: list[bytes | str]) -> list[bytes | str]:
    """Append what ``ws`` delivers within ``seconds`` to ``into`` (kept if the socket closes)."""
    loop = asyncio.get_running_loop()
    deadline = loop.time() + seconds
    while (left := deadline - loop.time()) > 0:
        try:
            into.append(await asyncio.wait_for(ws.recv(), left))
        except asyncio.TimeoutError:
            break
    return into


async def proxy_frames(url: str, cookie: str, send: list[bytes], *, seconds: float) -> list[bytes]:
    """What the dashboard WebSocket through the proxy, logged in with ``cookie``, delivers within
    ``seconds`` after ``send``."""
    ws_url = url.replace("http://", "ws://").rstrip("/") + "/dashboard"
    async with websockets.connect(ws_url, subprotocols=[VISER_SUBPROTOCOL], max_size=None,
                                  additional_headers={"Cookie": f"gt_session={cookie}"}) as ws:
        for m in send:
            await ws.send(m)
        return [f for f in await _collect(ws, seconds, into=[]) if isinstance(f, bytes)]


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


@contextlib.contextmanager
def running_demo(session_dir: Path, root: Path, *, rig: Path | None = None) -> Iterator[types.SimpleNamespace]:
    """``gazetable demo --replay session_dir --no-analysis`` on free loopback ports, data in ``root``;
    yields its process, output, URL, ports, first-run password and config file. Stopped by SIGTERM."""
    web_port, zenoh_port = free_port(), free_port()
    cfg = root / "gazetable.toml"
    cfg.write_text(f'data_dir = "{root / "data"}"\n' + (f'rig = "{rig}"\n' if rig else "")
                   + f'[zenoh]\nlisten = ["tcp/127.0.0.1:{zenoh_port}"]\n[web]\nport = {web_port}\n')
    args = [sys.executable, "-m", "gazetable", "demo", "--replay", str(session_dir), "--no-analysis",
            "--config", str(cfg)]
    with running(args, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=child_env()) as proc:
        out = Output(proc)
        line = out.wait_for("one-time password", timeout_s=90)
        out.wait_for("daemon running", timeout_s=60)
        demo = types.SimpleNamespace(proc=proc, out=out, url=f"http://127.0.0.1:{web_port}/", web_port=web_port,
                                     zenoh_port=zenoh_port, config=cfg,
                                     password=re.search(r"one-time password (\S+)", line).group(1))
        yield demo
        demo.exit_code = stop(proc, timeout_s=30)


@contextlib.contextmanager
def logged_in(url: str, user: str, password: str) -> Iterator[httpx.Client]:
    """An httpx client logged in as ``user``, sending the CSRF token on every request."""
    with httpx.Client(base_url=url, timeout=10.0) as c:
        r = c.post("/login", json={"username": user, "password": password})
        if r.status_code != 200:
            raise AssertionError(f"login as {user!r}: {r.status_code} {r.text}")
        c.headers["X-CSRF-Token"] = r.json()["csrf_token"]
        yield c


def login_burst(url: str, *, attempts: int) -> list[httpx.Response]:
    """Wrong passwords for ``attempts`` different user names from this address, each with a
    different X-Forwarded-For (which must not count without a trusted proxy)."""
    with httpx.Client(base_url=url, timeout=10.0) as c:
        return [c.post("/login", json={"username": f"guess{i}", "password": "wrong password!"},
                       headers={"X-Forwarded-For": f"10.1.1.{i}"}) for i in range(attempts)]


def admin_sweep(admin: httpx.Client, therapist: httpx.Client) -> dict[str, Any]:
    """Every documented operation called by both with harmless parameters: which answer the
    therapist 'admin role needed', and which of the admin-tagged ones did not."""
    ops = [op for op in operations(admin.get("/openapi.json").json()) if op[:2] not in NEVER_SWEPT]
    admin_ops = {(m, p) for m, p, tags in ops if "admin" in tags}
    refused_therapist, refused_admin = set(), set()
    for method, path, _ in ops:
        r = call_with_dummies(therapist, method, path)
        if r.status_code == 403 and "admin role needed" in r.json().get("detail", ""):
            refused_therapist.add((method, path))
        if call_with_dummies(admin, method, path).status_code == 403:
            refused_admin.add((method, path))
    return {"operations": len(ops), "admin_ops": admin_ops, "refused_therapist": refused_therapist,
            "open_to_therapist": admin_ops - refused_therapist, "refused_admin": refused_admin}
