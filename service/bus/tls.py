"""The table's TLS link to the clinic router, watched: a refused certificate is a logged state.

Zenoh retries a peer's connect endpoints in the background and says nothing to the application
when the router refuses the handshake, so :class:`LinkWatch` checks whether a router is linked
and, while none is, makes one TLS handshake of its own with the table's certificate to each
``tls/`` endpoint: the router's alert (certificate expired, unknown CA, none sent) names the
reason, logged once with the router's address. The daemon runs on either way (the robot's local
link, the store) and the log says when the clinic link is back.
"""

from __future__ import annotations

import logging
import socket
import ssl
import threading
from collections.abc import Callable

from gazetable.service.bus.config import TlsFiles

logger = logging.getLogger(__name__)

CHECK_EVERY_S = 10.0


def _host_port(endpoint: str) -> tuple[str, int]:
    addr = endpoint.split("/", 1)[1].split("#", 1)[0]
    host, port = addr.rsplit(":", 1)
    return host.strip("[]"), int(port)


def probe(endpoint: str, tls: TlsFiles, *, timeout_s: float = 3.0) -> str | None:
    """Why the peer at ``endpoint`` refuses a TLS link with ``tls`` (None: it accepted it).

    In TLS 1.3 a server's verdict on the client's certificate arrives after the handshake, as
    an alert on the first read; silence until the timeout means the link was accepted.
    """
    host, port = _host_port(endpoint)
    try:
        ctx = ssl.create_default_context(cafile=tls.ca)
        ctx.load_cert_chain(tls.cert, tls.key)
    except (OSError, ssl.SSLError) as exc:
        return f"cannot load this node's certificate ({exc})"
    try:
        with socket.create_connection((host, port), timeout=timeout_s) as raw:
            with ctx.wrap_socket(raw, server_hostname=host) as s:
                s.settimeout(timeout_s)
                try:
                    s.recv(1)
                except (TimeoutError, socket.timeout):
                    pass
                return None
    except ssl.SSLCertVerificationError as exc:
        return f"the router's certificate does not verify ({exc.verify_message})"
    except ssl.SSLError as exc:
        return f"the router refused this table's certificate ({exc.reason or exc})".replace("_", " ").lower()
    except OSError as exc:
        return f"unreachable ({exc.strerror or exc})"


class LinkWatch:
    """Logs the state of the links to ``endpoints`` (refused with the reason, or linked)."""

    def __init__(self, endpoints: list[str], tls: TlsFiles, *, linked: Callable[[], bool],
                 every_s: float = CHECK_EVERY_S) -> None:
        self.endpoints = [ep for ep in endpoints if ep.startswith("tls/")]
        self.tls = tls
        self.linked = linked
        self.every_s = every_s
        self.state: dict[str, str | None] = {}
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name="bus-linkwatch", daemon=True)

    def start(self) -> "LinkWatch":
        if self.endpoints:
            self._thread.start()
        return self

    def stop(self) -> None:
        self._stop.set()
        if self._thread.is_alive():
            self._thread.join(5.0)

    def check(self) -> None:
        """One look: when no router is linked, probe each endpoint and log what changed."""
        up = self.linked()
        for ep in self.endpoints:
            why = None if up else probe(ep, self.tls)
            if not up and why is None:
                continue  # the handshake is accepted: Zenoh links at its next retry
            if ep in self.state and self.state[ep] == why:
                continue
            if why is None:
                logger.info("clinic router %s: linked", ep)
            else:
                logger.error("clinic router %s: not linked: %s; this table runs on (its store and its local "
                             "robot link), live streams to the clinic are off", ep, why)
            self.state[ep] = why

    def _run(self) -> None:
        self._stop.wait(2.0)  # Zenoh's own first connection attempt
        while not self._stop.is_set():
            try:
                self.check()
            except Exception:  # noqa: BLE001 - a diagnostic must not end the daemon
                logger.exception("clinic router link check failed")
            self._stop.wait(self.every_s)
