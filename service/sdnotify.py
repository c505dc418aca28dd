"""systemd's notify protocol (READY, WATCHDOG, STATUS, STOPPING) without a libsystemd binding.

The daemon calls :meth:`Notifier.ready` once the pipeline runs and :meth:`Notifier.watchdog`
from the frame loop only, so a hung stage stops the pings and systemd restarts the service.
Outside systemd (no ``$NOTIFY_SOCKET``) every call is a no-op.
"""

from __future__ import annotations

import logging
import os
import socket
import time

logger = logging.getLogger(__name__)


class Notifier:
    """Sends datagrams to ``$NOTIFY_SOCKET`` (a path or an abstract ``@name``)."""

    def __init__(self, *, socket_path: str | None = None) -> None:
        self._path = socket_path if socket_path is not None else os.environ.get("NOTIFY_SOCKET", "")
        self._sock: socket.socket | None = None
        usec = os.environ.get("WATCHDOG_USEC", "")
        self.watchdog_interval_s: float | None = int(usec) / 2e6 if usec.isdigit() and int(usec) > 0 else None
        self._last_ping = 0.0
        if self._path:
            self._sock = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM | socket.SOCK_CLOEXEC)

    @property
    def enabled(self) -> bool:
        return self._sock is not None

    def _send(self, msg: str) -> None:
        if self._sock is None:
            return
        addr = "\0" + self._path[1:] if self._path.startswith("@") else self._path
        try:
            self._sock.sendto(msg.encode(), addr)
        except OSError as exc:  # systemd gone or socket unwritable: say so once per kind
            logger.warning("sd_notify %s failed: %s", msg.split("=")[0], exc)

    def ready(self, status: str = "") -> None:
        self._send("READY=1" + (f"\nSTATUS={status}" if status else ""))

    def status(self, status: str) -> None:
        self._send(f"STATUS={status}")

    def stopping(self) -> None:
        self._send("STOPPING=1")

    def watchdog(self, *, force: bool = False) -> None:
        """Ping at most every half watchdog period (cheap to call per frame)."""
        now = time.monotonic()
        interval = self.watchdog_interval_s or 1.0
        if force or now - self._last_ping >= interval:
            self._last_ping = now
            self._send("WATCHDOG=1")

    def close(self) -> None:
        if self._sock is not None:
            self._sock.close()
            self._sock = None
