"""A reverse proxy for the viser dashboard under ``/dashboard/``, behind the API's login.

viser runs its own HTTP + WebSocket server on a loopback port that answers only requests with
the per-start secret (:class:`~gazetable.web.upstream.Upstream`), which only this proxy adds.
The browser only ever talks to the API: ``GET /dashboard/...`` is forwarded over HTTP, and the
client's WebSocket (which viser opens at the page URL without the trailing slash, ``/dashboard``)
is bridged frame by frame, passing the ``viser-v*`` subprotocol the client asked for. The
AuthGate in front of the app checks the login and the Origin of both. From the browser to viser
only the message types the dashboard uses pass (:data:`CLIENT_MESSAGES`, an allow-list); any
other (``ShareUrlRequest`` first of all) is dropped, counted and logged once per peer and type.
"""

from __future__ import annotations

import asyncio
import logging
import threading
from collections import Counter
from typing import Callable

import httpx
import msgspec
import websockets
from fastapi import FastAPI, Request, WebSocket
from fastapi.responses import RedirectResponse, Response
from starlette.websockets import WebSocketDisconnect
from websockets.asyncio.client import connect as ws_connect

from gazetable.web.refusals import RefusalLog
from gazetable.web.upstream import UPSTREAM_HEADER, Upstream

logger = logging.getLogger(__name__)

DASHBOARD_PATH = "/dashboard"
# What viser's client sends while the therapist looks around and uses the panels (camera moves;
# text, checkbox, number, slider, dropdown and button changes). Nothing else reaches viser.
CLIENT_MESSAGES = frozenset({"ViewerCameraMessage", "GuiUpdateMessage"})
# Hop-by-hop headers are for one connection only (RFC 9110 7.6.1); never forward them. Neither the
# browser's Origin and cookies nor anything claiming to be the upstream secret goes upstream.
_HOP = frozenset({"connection", "keep-alive", "proxy-authenticate", "proxy-authorization", "te", "trailer",
                  "transfer-encoding", "upgrade", "content-length", "content-encoding", "host", "cookie",
                  "origin", UPSTREAM_HEADER})


def message_type(frame: bytes | str) -> str:
    """The viser message type of a client frame, or a description of why it has none."""
    if isinstance(frame, str):
        return "text frame"
    try:
        decoded = msgspec.msgpack.decode(frame)
    except msgspec.DecodeError:
        return "undecodable frame"
    kind = decoded.get("type") if isinstance(decoded, dict) else None
    return kind if isinstance(kind, str) else "frame without a type"


class Viewers:
    """Who has the dashboard open now (account names, one count per bridged WebSocket).

    viser does not say which browser pressed a button, so the dashboard's replay writes its
    audit row in the name of everyone who has it open at that moment."""

    def __init__(self) -> None:
        self._open: Counter[str] = Counter()
        self._lock = threading.Lock()

    def opened(self, user: str) -> None:
        with self._lock:
            self._open[user] += 1

    def closed(self, user: str) -> None:
        with self._lock:
            self._open[user] -= 1
            if self._open[user] <= 0:
                del self._open[user]

    def names(self) -> list[str]:
        with self._lock:
            return sorted(self._open)


def dropped_messages() -> RefusalLog:
    """Where the bridge counts the client messages it does not pass (by message type)."""
    return RefusalLog("dashboard proxy", verb="dropped")


def mount_dashboard(app: FastAPI, *, upstream: Upstream, dropped: RefusalLog, login_alive: Callable[[str], bool],
                    viewers: Viewers, path: str = DASHBOARD_PATH, recheck_s: float = 1.0) -> None:
    """Add the proxy routes for the viser server of ``upstream`` under ``path``.

    A bridged WebSocket ends within ``recheck_s`` of its login ending (logout, password change,
    account removed): ``login_alive(token)`` is asked that often.
    """
    upstream_http = f"http://{upstream.host}:{upstream.port}"
    upstream_ws = f"ws://{upstream.host}:{upstream.port}"

    @app.get(path, include_in_schema=False)
    def _slash() -> RedirectResponse:
        return RedirectResponse(path + "/", status_code=307)

    @app.get(path + "/{rest:path}", include_in_schema=False)
    async def _http(rest: str, request: Request) -> Response:
        headers = {k: v for k, v in request.headers.items() if k.lower() not in _HOP} | upstream.headers()
        try:
            # A client per request: the dashboard loads one page and a few files, then lives on the WebSocket.
            async with httpx.AsyncClient(base_url=upstream_http, timeout=10.0) as client:
                up = await client.get("/" + rest, params=request.query_params, headers=headers)
        except httpx.HTTPError as exc:
            logger.warning("dashboard upstream %s unreachable: %s", upstream_http, exc)
            return Response(f"dashboard not reachable ({exc.__class__.__name__})", status_code=502)
        out_headers = {k: v for k, v in up.headers.items() if k.lower() not in _HOP}
        return Response(up.content, status_code=up.status_code, headers=out_headers)

    async def _bridge(websocket: WebSocket) -> None:
        wanted = [p for p in websocket.scope.get("subprotocols", []) if p.startswith("viser-v")]
        try:
            viser_ws = await ws_connect(upstream_ws, subprotocols=wanted or None, max_size=None,
                                        compression=None, open_timeout=5.0, additional_headers=upstream.headers())
        except (OSError, websockets.exceptions.WebSocketException, asyncio.TimeoutError) as exc:
            logger.warning("dashboard WebSocket upstream %s unreachable: %s", upstream_ws, exc)
            await websocket.close(code=1011)
            return
        peer = websocket.client.host if websocket.client else "?"
        user = str(websocket.scope.get("state", {}).get("user"))
        async with viser_ws:
            await websocket.accept(subprotocol=viser_ws.subprotocol)

            async def down() -> None:  # viser -> browser
                async for msg in viser_ws:
                    if isinstance(msg, bytes):
                        await websocket.send_bytes(msg)
                    else:
                        await websocket.send_text(msg)

            async def up() -> None:  # browser -> viser, allow-listed message types only
                while True:
                    msg = await websocket.receive()
                    if msg["type"] == "websocket.disconnect":
                        return
                    frame = msg.get("bytes") if msg.get("bytes") is not None else msg.get("text")
                    if frame is None:
                        continue
                    kind = message_type(frame)
                    if kind in CLIENT_MESSAGES:
                        await viser_ws.send(frame)
                    else:
                        dropped.refuse(peer, kind, "a client message")

            async def watch() -> None:  # the login behind this socket may end while it is open
                token = websocket.scope.get("state", {}).get("login") or ""
                while login_alive(token):
                    await asyncio.sleep(recheck_s)
                logger.info("dashboard WebSocket of %s closed: the login ended", user)

            viewers.opened(user)
            tasks = [asyncio.create_task(down()), asyncio.create_task(up()), asyncio.create_task(watch())]
            try:
                done, pending = await asyncio.wait(tasks, return_when=asyncio.FIRST_COMPLETED)
                for t in pending:
                    t.cancel()
                for t in done:
                    exc = t.exception()
                    if exc is not None and not isinstance(exc, (WebSocketDisconnect,
                                                                 websockets.exceptions.ConnectionClosed)):
                        logger.warning("dashboard WebSocket bridge ended: %r", exc)
            finally:
                viewers.closed(user)
                try:
                    await websocket.close()
                except (RuntimeError, WebSocketDisconnect):  # already closed by the browser
                    pass

    app.add_api_websocket_route(path, _bridge)
    app.add_api_websocket_route(path + "/", _bridge)
