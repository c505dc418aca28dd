"""A reverse proxy for the viser dashboard under ``/dashboard/``, behind the API's login.

viser runs its own HTTP + WebSocket server on a loopback port. The browser only ever talks to
the API: ``GET /dashboard/...`` is forwarded over HTTP, and the client's WebSocket (which viser
opens at the page URL without the trailing slash, ``/dashboard``) is bridged frame by frame,
passing the ``viser-v*`` subprotocol the client asked for. The AuthGate in front of the app
checks both, so the dashboard has no unauthenticated door; viser's own port stays on 127.0.0.1.
"""

from __future__ import annotations

import asyncio
import logging

import httpx
import websockets
from fastapi import FastAPI, Request, WebSocket
from fastapi.responses import RedirectResponse, Response
from starlette.websockets import WebSocketDisconnect
from websockets.asyncio.client import connect as ws_connect

logger = logging.getLogger(__name__)

DASHBOARD_PATH = "/dashboard"
# Hop-by-hop headers are for one connection only (RFC 9110 7.6.1); never forward them.
_HOP = frozenset({"connection", "keep-alive", "proxy-authenticate", "proxy-authorization", "te", "trailer",
                  "transfer-encoding", "upgrade", "content-length", "content-encoding", "host", "cookie"})


def mount_dashboard(app: FastAPI, *, viser_port: int, host: str = "127.0.0.1",
                    path: str = DASHBOARD_PATH) -> None:
    """Add the proxy routes for a viser server at ``host:viser_port`` under ``path``."""
    upstream_http = f"http://{host}:{viser_port}"
    upstream_ws = f"ws://{host}:{viser_port}"

    @app.get(path, include_in_schema=False)
    def _slash() -> RedirectResponse:
        return RedirectResponse(path + "/", status_code=307)

    @app.get(path + "/{rest:path}", include_in_schema=False)
    async def _http(rest: str, request: Request) -> Response:
        headers = {k: v for k, v in request.headers.items() if k.lower() not in _HOP}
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
            upstream = await ws_connect(upstream_ws, subprotocols=wanted or None, max_size=None,
                                        compression=None, open_timeout=5.0)
        except (OSError, websockets.exceptions.WebSocketException, asyncio.TimeoutError) as exc:
            logger.warning("dashboard WebSocket upstream %s unreachable: %s", upstream_ws, exc)
            await websocket.close(code=1011)
            return
        async with upstream:
            await websocket.accept(subprotocol=upstream.subprotocol)

            async def down() -> None:  # viser -> browser
                async for msg in upstream:
                    if isinstance(msg, bytes):
                        await websocket.send_bytes(msg)
                    else:
                        await websocket.send_text(msg)

            async def up() -> None:  # browser -> viser
                while True:
                    msg = await websocket.receive()
                    if msg["type"] == "websocket.disconnect":
                        return
                    if msg.get("bytes") is not None:
                        await upstream.send(msg["bytes"])
                    elif msg.get("text") is not None:
                        await upstream.send(msg["text"])

            tasks = [asyncio.create_task(down()), asyncio.create_task(up())]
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
                try:
                    await websocket.close()
                except (RuntimeError, WebSocketDisconnect):  # already closed by the browser
                    pass

    app.add_api_websocket_route(path, _bridge)
    app.add_api_websocket_route(path + "/", _bridge)
