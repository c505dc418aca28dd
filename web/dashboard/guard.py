"""viser's own port answers the API's proxy only: a per-start secret, checked before the handshake.

viser (1.1.1) serves its client page and its WebSocket from one ``websockets.asyncio.server.serve``
on a TCP port of its own and checks neither a login nor the Origin, so any local process or any
web page open in the table PC's browser could read the scene and press the panel's buttons.
While :func:`start_viser` builds the ``ViserServer``, ``serve`` is wrapped so the server viser
starts gets a ``process_request`` that runs before viser's own: a request without this start's
secret in :data:`~gazetable.web.upstream.UPSTREAM_HEADER`, or with any ``Origin`` (browsers
always send one; the proxy sends none), is answered 403 before the WebSocket handshake
completes, so not one scene byte leaves. If a viser upgrade starts its server another way, the
wrapper is never called and :func:`start_viser` refuses to run the dashboard (fail closed).
viser's start-up banner (which names its address) is captured instead of printed, and its
share-URL handlers refuse: the dashboard is never tunnelled out of the room.
"""

from __future__ import annotations

import contextlib
import hmac
import http
import logging
import secrets
import threading
from typing import Any, Callable, Iterator

import rich
import viser
import websockets.asyncio.server

from gazetable.web.refusals import RefusalLog
from gazetable.web.upstream import UPSTREAM_HEADER, Upstream

logger = logging.getLogger(__name__)

# ``serve`` is swapped module-wide while a ViserServer starts: one start at a time.
_SERVE_LOCK = threading.Lock()
_REFUSAL = "gazetable: the dashboard is reached through the API's /dashboard/ after login only\n"


class GuardError(RuntimeError):
    """viser started its server in a way the guard could not wrap: the dashboard does not run."""


class ViserGuard:
    """The per-start secret and what was refused (counted by reason, logged once per peer and reason)."""

    def __init__(self) -> None:
        self.secret = secrets.token_urlsafe(32)
        self.refused = RefusalLog("viser port")
        self.servers_guarded = 0

    def check(self, connection: Any, request: Any) -> Any:
        """``None`` to let viser answer, else the 403 response that ends the connection."""
        sent = request.headers.get(UPSTREAM_HEADER, "")
        if not hmac.compare_digest(sent.encode("utf-8", "replace"), self.secret.encode()):
            reason = "no upstream secret"
        elif "Origin" in request.headers:
            reason = "an Origin header"
        else:
            return None
        peer = connection.remote_address[0] if connection.remote_address else "?"
        self.refused.refuse(peer, reason, "a request (only the API's proxy may connect)")
        return connection.respond(http.HTTPStatus.FORBIDDEN, _REFUSAL)

    def _chain(self, inner: Callable[[Any, Any], Any] | None) -> Callable[[Any, Any], Any]:
        def process_request(connection: Any, request: Any) -> Any:
            refused = self.check(connection, request)
            if refused is not None or inner is None:
                return refused
            return inner(connection, request)  # websockets awaits it if viser's is a coroutine
        return process_request

    @contextlib.contextmanager
    def wrapping_serve(self) -> Iterator[None]:
        """While inside, servers whose handler comes from viser get the secret check first."""
        original = websockets.asyncio.server.serve

        def serve(handler: Any, *args: Any, **kwargs: Any) -> Any:
            if str(getattr(handler, "__module__", "")).startswith("viser"):
                kwargs["process_request"] = self._chain(kwargs.get("process_request"))
                self.servers_guarded += 1
            return original(handler, *args, **kwargs)

        with _SERVE_LOCK:
            websockets.asyncio.server.serve = serve  # type: ignore[misc, assignment]
            try:
                yield
            finally:
                websockets.asyncio.server.serve = original  # type: ignore[misc]


def _refuse_share_url(*_: Any, **__: Any) -> None:
    logger.warning("viser: refused a share-URL request (the dashboard is never tunnelled out of the room)")
    return None


def start_viser(*, host: str = "127.0.0.1", port: int) -> tuple[viser.ViserServer, Upstream, ViserGuard]:
    """A ``ViserServer`` on loopback that only the holder of the returned :class:`Upstream` reaches.

    Raises:
        GuardError: the secret check did not reach viser's server (it was stopped again).
    """
    # websockets logs viser's address ("server listening on ...") and every refusal at INFO; the
    # guard logs refusals itself, once per peer, and the address is nobody's business.
    logging.getLogger("websockets.server").setLevel(logging.WARNING)
    guard = ViserGuard()
    with guard.wrapping_serve(), rich.get_console().capture() as banner:  # the capture is this thread's only
        server = viser.ViserServer(host=host, port=port, verbose=False)
    logger.debug("viser's banner withheld (%d characters)", len(banner.get()))
    if guard.servers_guarded == 0:
        server.stop()
        raise GuardError(f"viser {viser.__version__} did not start its server through "
                         "websockets.asyncio.server.serve, so its port would be open without the login; "
                         "the dashboard does not run (pin viser==1.1.1 or adapt gazetable/web/dashboard/guard.py)")
    server.request_share_url = _refuse_share_url  # type: ignore[method-assign]
    server.disconnect_share_url = _refuse_share_url  # type: ignore[method-assign]
    return server, Upstream(port=int(server.get_port()), secret=guard.secret, host=host, refused=guard.refused), guard
