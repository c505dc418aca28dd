"""The store's one writer thread: queued rows, batched into one transaction per interval.

The frame loop never waits on the disk: rows are queued (bounded; when full they are dropped
and counted, never blocking). The thread commits at least every ``commit_interval_s`` so at
most that much data is in flight when the process dies. Operations that need an answer (a new
session id) run on the same thread, after the rows queued before them, so ordering holds.
A full or read-only disk is fatal for writing: the batch is rolled back, ``on_fatal`` is
called once with a message, and later rows are refused (counted) while calls are still tried
(marking the session stopped usually still fits).
"""

from __future__ import annotations

import logging
import queue
import sqlite3
import threading
import time
from collections.abc import Callable
from concurrent.futures import Future
from dataclasses import dataclass
from pathlib import Path
from typing import Any

logger = logging.getLogger(__name__)

_FATAL_CODES = {sqlite3.SQLITE_FULL, sqlite3.SQLITE_READONLY, sqlite3.SQLITE_IOERR, sqlite3.SQLITE_CANTOPEN,
                sqlite3.SQLITE_PERM}
_STOP = object()


@dataclass(slots=True)
class _Call:
    fn: Callable[[sqlite3.Connection], Any]
    future: Future


def is_fatal(exc: sqlite3.Error) -> bool:
    """Errors that more retries cannot fix (disk full, read-only, I/O)."""
    code = getattr(exc, "sqlite_errorcode", None)
    if code is not None and (code & 0xFF) in _FATAL_CODES:
        return True
    text = str(exc).lower()
    return "disk is full" in text or "readonly" in text or "disk i/o" in text


def describe(exc: sqlite3.Error, path: Path) -> str:
    code = getattr(exc, "sqlite_errorcode", 0) & 0xFF
    if code == sqlite3.SQLITE_FULL or "full" in str(exc).lower():
        return f"{path}: the disk is full ({exc}); free space in {path.parent} and start a new session"
    if code in (sqlite3.SQLITE_READONLY, sqlite3.SQLITE_PERM) or "readonly" in str(exc).lower():
        return f"{path}: the database is read-only ({exc}); check the permissions of {path.parent}"
    if code == sqlite3.SQLITE_IOERR:  # EFBIG/ENOSPC on some writes surface as I/O errors, not SQLITE_FULL
        return (f"{path}: cannot write ({exc}): the disk may be full, over a file size limit or failing; "
                f"check free space in {path.parent} and start a new session")
    return f"{path}: cannot write ({exc})"


class StoreWriter:
    """Owns the write connection and the thread that uses it."""

    def __init__(self, connect: Callable[[], sqlite3.Connection], *, path: Path, commit_interval_s: float = 0.25,
                 max_batch_rows: int = 5000, max_queue: int = 500_000,
                 on_fatal: Callable[[str], None] | None = None) -> None:
        if not 0 < commit_interval_s <= 1.0:
            raise ValueError(f"commit_interval_s must be in (0, 1] (the in-flight bound), got {commit_interval_s}")
        self._connect = connect
        self.path = path
        self.commit_interval_s = commit_interval_s
        self.max_batch_rows = max_batch_rows
        self._q: queue.Queue[Any] = queue.Queue(maxsize=max_queue)
        self._on_fatal = on_fatal
        self.failure: str | None = None
        self.rows_written = 0
        self.rows_dropped = 0
        self.rows_bad = 0
        self.commits = 0
        self._warned: set[str] = set()
        self._ready: Future = Future()
        self._thread = threading.Thread(target=self._run, name="store-writer", daemon=True)
        self._thread.start()
        self._ready.result()  # re-raises an open failure in the caller

    # -- caller side ---------------------------------------------------------------------------
    def put(self, sql: str, row: tuple[Any, ...]) -> bool:
        """Queue one row; False when it was refused (store failed or queue full), never blocks."""
        if self.failure is not None:
            self.rows_dropped += 1
            return False
        try:
            self._q.put_nowait((sql, row))
            return True
        except queue.Full:
            self.rows_dropped += 1
            self._warn_once("full", "store queue full (%d rows): dropping rows; the disk is too slow",
                            self._q.maxsize)
            return False

    def call(self, fn: Callable[[sqlite3.Connection], Any], *, timeout_s: float = 10.0) -> Any:
        """Run ``fn(conn)`` on the writer thread after everything queued so far; return its result."""
        if not self._thread.is_alive():
            raise RuntimeError(f"{self.path}: the store writer is closed")
        fut: Future = Future()
        self._q.put(_Call(fn, fut), timeout=timeout_s)
        return fut.result(timeout=timeout_s)

    def flush(self, *, timeout_s: float = 10.0) -> None:
        """Wait until every row queued so far is committed (or refused)."""
        self.call(lambda conn: None, timeout_s=timeout_s)

    def close(self, *, timeout_s: float = 5.0) -> None:
        if self._thread.is_alive():
            self._q.put(_STOP)
            self._thread.join(timeout_s)
            if self._thread.is_alive():
                logger.error("%s: store writer did not stop within %.1f s", self.path, timeout_s)

    def stats(self) -> dict[str, Any]:
        return {"rows_written": self.rows_written, "rows_dropped": self.rows_dropped, "rows_bad": self.rows_bad,
                "commits": self.commits, "queued": self._q.qsize(), "failure": self.failure}

    # -- writer thread -------------------------------------------------------------------------
    def _run(self) -> None:
        try:
            conn = self._connect()
        except BaseException as exc:  # noqa: BLE001 - handed to the opener
            self._ready.set_exception(exc)
            return
        self._ready.set_result(None)
        try:
            self._loop(conn)
        finally:
            conn.close()

    def _loop(self, conn: sqlite3.Connection) -> None:
        while True:
            item = self._q.get()
            batch: dict[str, list[tuple[Any, ...]]] = {}
            n = 0
            deadline = time.monotonic() + self.commit_interval_s
            # Gather rows until the interval ends, the batch is big, or a call/stop needs ordering.
            while isinstance(item, tuple):
                batch.setdefault(item[0], []).append(item[1])
                n += 1
                remaining = deadline - time.monotonic()
                if n >= self.max_batch_rows or remaining <= 0:
                    item = None
                    break
                try:
                    item = self._q.get(timeout=remaining)
                except queue.Empty:
                    item = None
            if batch:
                self._write(conn, batch)
            if item is _STOP:
                return
            if isinstance(item, _Call):
                self._do_call(conn, item)

    def _write(self, conn: sqlite3.Connection, batch: dict[str, list[tuple[Any, ...]]]) -> None:
        n = sum(len(r) for r in batch.values())
        if self.failure is not None:
            self.rows_dropped += n
            return
        try:
            conn.execute("BEGIN")
            for sql, rows in batch.items():
                conn.executemany(sql, rows)
            conn.execute("COMMIT")
            self.rows_written += n
            self.commits += 1
        except sqlite3.Error as exc:
            self._rollback(conn)
            if is_fatal(exc):
                self.rows_dropped += n
                self._fail(describe(exc, self.path))
            else:
                self._write_rows_singly(conn, batch, exc)

    def _write_rows_singly(self, conn: sqlite3.Connection, batch: dict[str, list[tuple[Any, ...]]],
                           first: sqlite3.Error) -> None:
        # A bad row (e.g. an unknown session id) must not cost its neighbours: retry one by one.
        self._warn_once(f"bad:{first}", "%s: rejected row(s): %s", self.path, first)
        conn.execute("BEGIN")
        for sql, rows in batch.items():
            for row in rows:
                try:
                    conn.execute(sql, row)
                    self.rows_written += 1
                except sqlite3.Error as exc:
                    if is_fatal(exc):
                        self._rollback(conn)
                        self._fail(describe(exc, self.path))
                        return
                    self.rows_bad += 1
        try:
            conn.execute("COMMIT")
            self.commits += 1
        except sqlite3.Error as exc:
            self._rollback(conn)
            self._fail(describe(exc, self.path))

    def _do_call(self, conn: sqlite3.Connection, call: _Call) -> None:
        try:
            conn.execute("BEGIN")
            result = call.fn(conn)
            conn.execute("COMMIT")
            call.future.set_result(result)
        except BaseException as exc:  # noqa: BLE001 - handed to the caller
            self._rollback(conn)
            if isinstance(exc, sqlite3.Error) and is_fatal(exc):
                self._fail(describe(exc, self.path))
            call.future.set_exception(exc)

    @staticmethod
    def _rollback(conn: sqlite3.Connection) -> None:
        if conn.in_transaction:
            try:
                conn.execute("ROLLBACK")
            except sqlite3.Error:
                pass

    def _fail(self, message: str) -> None:
        if self.failure is not None:
            return
        self.failure = message
        logger.error("%s", message)
        if self._on_fatal is not None:
            try:
                self._on_fatal(message)
            except Exception:  # noqa: BLE001 - a callback must not kill the writer
                logger.exception("store on_fatal callback failed")

    def _warn_once(self, key: str, msg: str, *args: Any) -> None:
        if key not in self._warned:
            self._warned.add(key)
            logger.warning(msg, *args)
