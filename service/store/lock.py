"""The data-directory lock: one daemon (one writer) per data directory.

``flock`` on ``<data_dir>/gazetable.lock`` is released by the kernel when the holder dies, so a
crash never leaves a stale lock; the file holds the holder's PID so a refused second daemon
can say who holds it.
"""

from __future__ import annotations

import errno
import fcntl
import logging
import os
from pathlib import Path

logger = logging.getLogger(__name__)

LOCK_NAME = "gazetable.lock"


class StoreError(RuntimeError):
    """The store cannot be used (read-only or full disk, locked, corrupt); the message says why."""


class StoreLockedError(StoreError):
    """Another process holds the data directory; ``pid`` names it (``None`` if unreadable)."""

    def __init__(self, message: str, pid: int | None) -> None:
        super().__init__(message)
        self.pid = pid


class DataDirLock:
    """An exclusive, non-blocking lock on a data directory, held until :meth:`release`."""

    def __init__(self, data_dir: str | Path) -> None:
        self.data_dir = Path(data_dir)
        self.path = self.data_dir / LOCK_NAME
        self._fd: int | None = None

    def acquire(self) -> "DataDirLock":
        try:
            self.data_dir.mkdir(parents=True, exist_ok=True)
            fd = os.open(self.path, os.O_RDWR | os.O_CREAT, 0o644)
        except OSError as exc:
            raise StoreError(f"data directory {self.data_dir} is not writable: {exc.strerror or exc} "
                             "(check its owner and permissions, or set data_dir in the config)") from None
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except OSError as exc:
            os.close(fd)
            if exc.errno not in (errno.EAGAIN, errno.EACCES, errno.EWOULDBLOCK):
                raise StoreError(f"{self.path}: cannot lock: {exc.strerror or exc}") from None
            pid = self._read_pid()
            who = f"process {pid}" if pid else "another process"
            raise StoreLockedError(f"data directory {self.data_dir} is in use by {who} "
                                   f"(lock {self.path}); stop it first or use another data_dir", pid) from None
        os.ftruncate(fd, 0)
        os.write(fd, f"{os.getpid()}\n".encode())
        self._fd = fd
        logger.debug("locked %s", self.path)
        return self

    def _read_pid(self) -> int | None:
        try:
            return int(self.path.read_text().strip() or 0) or None
        except (OSError, ValueError):
            return None

    def release(self) -> None:
        if self._fd is not None:
            fcntl.flock(self._fd, fcntl.LOCK_UN)
            os.close(self._fd)
            self._fd = None

    @property
    def held(self) -> bool:
        return self._fd is not None

    def __enter__(self) -> "DataDirLock":
        return self.acquire()

    def __exit__(self, *exc: object) -> None:
        self.release()
