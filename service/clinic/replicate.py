"""Store-and-forward replication of one table's store to the clinic store, exactly once.

A thread (``clinic-replicator``) reads committed rows through a read-only connection of its own,
so the session's writes never wait for it or for the network, and sends them in batches: one
PostgreSQL transaction holds a batch's rows of every table, the new positions and this table's
status row, so a batch is applied whole or not at all (a process killed mid-batch leaves
nothing). Each table's rows go in by ``COPY`` into a temporary staging table and one upsert
from it keyed by (table id, local id), so nothing can arrive twice.

At each connection the clinic's positions for this table are authoritative: a batch the clinic
committed just before this process died is not sent again, and a clinic store restored from an
older backup gets the rows it lost sent again. The positions are also kept in the table's own
store (``repl_state``), written through the store's writer after each commit. Before rows, the
clinic's tombstones are applied here (a child erased elsewhere) and this table's own are sent.

Replication pauses, with one logged message and local work untouched, when the clinic store's
schema differs from this gazetable's or when another machine already replicates under this table
id; it retries every :data:`PAUSE_RETRY_S`. An unreachable store is retried with backoff.
"""

from __future__ import annotations

import contextlib
import logging
import socket
import sqlite3
import threading
import time
from typing import Any

import psycopg

from gazetable.service.clinic import pg, pgschema, queries, sqlpg
from gazetable.service.clinic.settings import ClinicConfig
from gazetable.service.store import Store
from gazetable.service.store import replicated as rep

logger = logging.getLogger(__name__)

S = pg.SCHEMA
PAUSE_RETRY_S = 30.0
BACKOFF_MAX_S = 5.0
RETENTION_EVERY_S = 3600.0
REPORT_IDLE_S = 5.0  # how often a caught-up table refreshes its row in the clinic's list
_IN_CHUNK = 500  # row ids per IN (...) read of changed rows
_DIRTY = "_dirty"
_TOMB = "_tombstones"


class Paused(Exception):
    """Replication cannot go on until someone acts (the message says who and what)."""


class Replicator:
    """Replicates ``store`` (this table, ``table_id``) to the clinic store of ``cfg``.

    Args:
        store: the open (writing) store of this table.
        cfg: the ``[clinic]`` section.
        table_id: this table's id (the clinic refuses a second machine with the same one).
        host: this machine's name in the clinic's table list (default: the host name).
    """

    def __init__(self, store: Store, cfg: ClinicConfig, *, table_id: str, host: str | None = None) -> None:
        self.store = store
        self.cfg = cfg
        self.table_id = table_id
        self.host = host or socket.gethostname()
        self._stop = threading.Event()
        self._wake = threading.Event()
        self._thread: threading.Thread | None = None
        self._lock = threading.Lock()
        self._status: dict[str, Any] = {"state": "starting", "message": "", "rows_sent": 0, "batches": 0,
                                        "backlog_rows": None, "last_batch_s": None, "connected": False}
        self._told: str | None = None
        self._retention_at = -RETENTION_EVERY_S  # the first round applies it
        self._reported_at = 0.0
        self._final_deadline = 0.0
        self._reader: sqlite3.Connection | None = None

    # -- lifecycle ------------------------------------------------------------------------------
    def start(self) -> "Replicator":
        self._thread = threading.Thread(target=self._run, name="clinic-replicator", daemon=True)
        self._thread.start()
        return self

    def stop(self, *, final_sync_s: float = 5.0, timeout_s: float = 5.0) -> None:
        """Stop the thread; while connected it first sends what the session wrote last (at most
        ``final_sync_s``; the rest goes at the next start)."""
        self._final_deadline = time.monotonic() + final_sync_s
        self._stop.set()
        self._wake.set()
        if self._thread is not None:
            self._thread.join(timeout_s + final_sync_s)
            if self._thread.is_alive():
                logger.error("clinic replicator did not stop within %.0f s", timeout_s + final_sync_s)

    def wake(self) -> None:
        """Look for new rows now (a session ended, a child was erased)."""
        self._wake.set()

    def status(self) -> dict[str, Any]:
        with self._lock:
            return dict(self._status)

    def _set(self, **kw: Any) -> None:
        with self._lock:
            self._status.update(kw)

    def _tell(self, level: int, message: str) -> None:
        """Log a state change once (an outage or a pause is one line, not one per retry)."""
        if message != self._told:
            self._told = message
            logger.log(level, "%s", message)

    # -- the thread -----------------------------------------------------------------------------
    def _run(self) -> None:
        self._reader = sqlite3.connect(f"file:{self.store.path}?mode=ro", uri=True, isolation_level=None,
                                       timeout=5.0)
        backoff = 0.5
        try:
            while not self._stop.is_set():
                try:
                    with pg.connect(self.cfg, autocommit=True) as conn:
                        self._handshake(conn)
                        self._set(state="replicating", message="", connected=True)
                        self._tell(logging.INFO, f"clinic store {pg.where(self.cfg)}: replicating table "
                                                 f"{self.table_id}")
                        backoff = 0.5
                        self._loop(conn)
                except Paused as exc:
                    self._set(state="paused", message=str(exc), connected=False)
                    self._tell(logging.ERROR, f"clinic replication paused: {exc}; sessions are stored here")
                    self._sleep(PAUSE_RETRY_S)
                except (pg.ClinicStoreError, psycopg.Error) as exc:
                    if isinstance(exc, psycopg.Error) and not pg.is_connection_error(exc):
                        logger.exception("clinic replication: the clinic store refused a batch")
                    msg = str(exc) if isinstance(exc, pg.ClinicStoreError) else pg.first_line(exc)
                    self._set(state="down", message=msg, connected=False)
                    self._tell(logging.WARNING, f"clinic store unreachable ({msg}): sessions are stored here "
                                                "and sent when it is back")
                    self._sleep(backoff)
                    backoff = min(BACKOFF_MAX_S, backoff * 2)
        finally:
            self._reader.close()
            self._set(state="stopped", connected=False)

    def _sleep(self, seconds: float) -> None:
        self._wake.wait(seconds)
        self._wake.clear()

    def _loop(self, conn: psycopg.Connection) -> None:
        while True:
            stopping = self._stop.is_set()
            if stopping and time.monotonic() > self._final_deadline:
                return
            sent = self._cycle(conn)
            if stopping and sent == 0:
                return
            if sent == 0 and not stopping:
                self._sleep(self.cfg.poll_s)

    # -- connection set-up ----------------------------------------------------------------------
    def _local(self) -> dict[str, str]:
        assert self._reader is not None
        return rep.state(self._reader)

    def _handshake(self, conn: psycopg.Connection) -> None:
        found = pgschema.versions(conn)
        why = pgschema.mismatch(found)
        if why is not None:
            if found[0] > 0:
                with conn.transaction():
                    conn.execute(f"UPDATE {S}.tables SET paused = %s, last_seen = now() WHERE table_id = %s",
                                 (why, self.table_id))
            raise Paused(why)
        local = self._local()
        install = local["install_id"]
        with conn.transaction():
            row = conn.execute(
                f"INSERT INTO {S}.tables (table_id, install_id, host) VALUES (%s, %s, %s) ON CONFLICT (table_id) "
                "DO UPDATE SET host = EXCLUDED.host, last_seen = now(), paused = NULL "
                f"WHERE {S}.tables.install_id = EXCLUDED.install_id RETURNING table_id",
                (self.table_id, install, self.host)).fetchone()
            if row is None:
                other = conn.execute(f"SELECT host, install_id FROM {S}.tables WHERE table_id = %s",
                                     (self.table_id,)).fetchone()
                raise Paused(f"table id {self.table_id!r} is already replicated by host {other[0]!r} (store "
                             f"{other[1][:8]}); this is host {self.host!r} (store {install[:8]}): give one of them "
                             "another table_id (or restore this table's data directory)")
            for key, value in local.items():  # clamps of rows deleted here (erasure, retention)
                if key.startswith("clamp:"):
                    conn.execute(f"UPDATE {S}.positions SET position = LEAST(position, %s) WHERE table_id = %s "
                                 "AND tbl = %s", (int(value), self.table_id, key[6:]))
            server = dict(conn.execute(f"SELECT tbl, position FROM {S}.positions WHERE table_id = %s",
                                       (self.table_id,)).fetchall())
        self._adopt_positions(local, server)

    def _adopt_positions(self, local: dict[str, str], server: dict[str, int]) -> None:
        """The clinic's positions become this table's; where the clinic is behind what was sent
        (a restored backup, a new store) changed rows and tombstones are sent again."""
        mine = rep.positions(local)
        behind = any(server.get(t, 0) < p for t, p in mine.items()) or \
            server.get(_DIRTY, 0) < int(local.get("dirty_pos", 0))
        values: dict[str, Any] = {f"pos:{t}": server.get(t, 0) for t in mine}
        values["dirty_pos"] = max(server.get(_DIRTY, 0), 0) if not behind else int(local.get("dirty_pos", 0))
        values["tomb_pos"] = server.get(_TOMB, 0)

        def op(c: sqlite3.Connection) -> None:
            rep.set_state(c, values)
            rep.drop_state(c, [k for k in local if k.startswith("clamp:")])
            c.execute("DELETE FROM repl_dirty WHERE seq <= ?", (values["dirty_pos"],))
            if behind:
                for spec in rep.REPLICATED:
                    if spec.mutable:
                        rep.reseed_dirty(c, spec)
                c.execute("UPDATE tombstones SET sent = 0")
        if behind:
            logger.warning("clinic store %s is behind this table (restored from a backup, or new): sending "
                           "table %s's rows again from its positions", pg.where(self.cfg), self.table_id)
        self.store.writer.call(op)

    # -- one round ------------------------------------------------------------------------------
    def _cycle(self, conn: psycopg.Connection) -> int:
        """Apply the clinic's tombstones, send ours, then one batch of rows; returns rows sent."""
        self._apply_tombstones(conn)
        self._send_tombstones(conn)
        sent = self._send_batch(conn)
        if time.monotonic() - self._retention_at > RETENTION_EVERY_S:
            self._retention(conn)
        return sent

    def _apply_tombstones(self, conn: psycopg.Connection) -> None:
        after = int(self._local().get("tomb_pos", 0))
        with conn.transaction():
            rows = conn.execute(f"SELECT child_code, who, origin, server_seq FROM {S}.tombstones WHERE server_seq > %s "
                                "ORDER BY server_seq", (after,)).fetchall()
        for code, who, origin, seq in rows:
            assert self._reader is not None
            running = self._reader.execute("SELECT s.id FROM sessions s JOIN children c ON c.id = s.child_id WHERE "
                                           "c.code = ? AND s.state = 'running'", (code,)).fetchone()
            if running is not None:
                self._tell(logging.WARNING, f"child {code} was erased at {origin}: erasing here once their running "
                                            f"session {running[0]} ends")
                return
            removed = self.store.erase_child(code, who=f"clinic:{who}", from_clinic=True,
                                             detail=f"erased at {origin}")
            if removed:
                logger.info("child %s erased at %s: erased here too (%s)", code, origin,
                            ", ".join(f"{k} {v}" for k, v in removed.items() if v))
            self._save_positions(conn, {_TOMB: int(seq)}, local={"tomb_pos": int(seq)})

    def _send_tombstones(self, conn: psycopg.Connection) -> None:
        assert self._reader is not None
        pending = rep.unsent_tombstones(self._reader)
        if not pending:
            return
        with conn.transaction():
            for code, _at, who in pending:
                queries.erase_child(conn, code, who=who, origin=self.table_id)
        self.store.writer.call(lambda c: rep.mark_sent(c, [p[0] for p in pending]))

    def _send_batch(self, conn: psycopg.Connection) -> int:
        assert self._reader is not None
        local = self._local()
        pos = rep.positions(local)
        dirty_after = int(local.get("dirty_pos", 0))
        batch: list[tuple[rep.Replicated, list[str], list[tuple[Any, ...]]]] = []
        new_pos: dict[str, int] = {}
        changed, dirty_to = rep.dirty(self._reader, after=dirty_after, limit=self.cfg.batch_rows)
        for spec in rep.REPLICATED:
            cols = [c for c, _ in rep.columns(self._reader, spec.name)]
            if spec.mutable:
                ids = changed.get(spec.name, [])
                rows = [r for i in range(0, len(ids), _IN_CHUNK)
                        for r in rep.read_rows(self._reader, spec, row_ids=ids[i:i + _IN_CHUNK])]
            else:
                rows = rep.read_rows(self._reader, spec, after=pos[spec.name], limit=self.cfg.batch_rows)
                if rows:
                    new_pos[spec.name] = int(rows[-1][0])
            if rows:
                batch.append((spec, cols, rows))
        if not batch and dirty_to == dirty_after:
            if time.monotonic() - self._reported_at > REPORT_IDLE_S:
                self._report(conn, backlog=0, sent=0)
            self._set(backlog_rows=0)
            return 0
        n = sum(len(rows) for _, _, rows in batch)
        with conn.transaction():
            with conn.cursor() as cur:
                for spec, cols, rows in batch:  # COPY, then one set-based upsert per table
                    key = (spec.name, tuple(cols))
                    cur.execute(sqlpg.create_staging(*key))
                    with cur.copy(sqlpg.copy_in(*key)) as copy:
                        for r in rows:
                            copy.write_row((self.table_id, *r))
                    cur.execute(sqlpg.upsert(*key))
                codes = sorted({r[1] for _, _, rows in batch for r in rows if r[1]})
                cur.executemany(sqlpg.register_child(), [(c, self.table_id, c) for c in codes])
            self._save_positions(conn, {**new_pos, _DIRTY: dirty_to}, local=None)
            backlog = self._backlog({**pos, **new_pos}, dirty_to)
            self._report(conn, backlog=backlog, sent=n, in_transaction=True)
        self.store.writer.call(lambda c: (rep.set_state(c, {**{f"pos:{t}": p for t, p in new_pos.items()},
                                                            "dirty_pos": dirty_to}),
                                          c.execute("DELETE FROM repl_dirty WHERE seq <= ?", (dirty_to,))))
        with self._lock:
            self._status.update(rows_sent=self._status["rows_sent"] + n, batches=self._status["batches"] + 1,
                                backlog_rows=backlog, last_batch_s=time.time())
        return n

    def _backlog(self, pos: dict[str, int], dirty_to: int) -> int:
        """Rows (and changes) not yet sent once this batch is in."""
        assert self._reader is not None
        total = int(self._reader.execute("SELECT count(*) FROM repl_dirty WHERE seq > ?", (dirty_to,)).fetchone()[0])
        for name, p in pos.items():
            total += int(self._reader.execute(f"SELECT count(*) FROM {name} WHERE rowid > ?", (p,)).fetchone()[0])
        return max(0, total)

    def _save_positions(self, conn: psycopg.Connection, server: dict[str, int], *,
                        local: dict[str, Any] | None) -> None:
        with conn.transaction():  # nested in a batch's transaction: a savepoint of it
            conn.cursor().executemany(
                f"INSERT INTO {S}.positions VALUES (%s, %s, %s) ON CONFLICT (table_id, tbl) DO UPDATE "
                "SET position = EXCLUDED.position", [(self.table_id, t, int(p)) for t, p in server.items()])
        if local:
            self.store.writer.call(lambda c: rep.set_state(c, local))

    def _report(self, conn: psycopg.Connection, *, backlog: int, sent: int, in_transaction: bool = False) -> None:
        """This table's row in the clinic's list: contact, rows waiting, and when it last caught up.
        Last in a batch's transaction (a lock on this row holds the batch up, uncommitted)."""
        self._reported_at = time.monotonic()
        ctx = contextlib.nullcontext() if in_transaction else conn.transaction()
        with ctx:
            conn.execute(f"UPDATE {S}.tables SET last_seen = now(), backlog_rows = %s, rows_received = rows_received "
                         "+ %s, last_batch = CASE WHEN %s > 0 THEN now() ELSE last_batch END, caught_up = CASE WHEN "
                         "%s = 0 THEN now() ELSE caught_up END WHERE table_id = %s",
                         (backlog, sent, sent, backlog, self.table_id))

    def _retention(self, conn: psycopg.Connection) -> None:
        """The clinic's retention period, here on rows already sent and at the clinic (hourly)."""
        self._retention_at = time.monotonic()
        with conn.transaction():
            months = queries.retention_months(conn)
            if months is not None and queries.retention_due(conn, every_s=RETENTION_EVERY_S):
                queries.apply_retention(conn)
        if months is None:
            return
        pos = rep.positions(self._local())
        removed = self.store.writer.call(lambda c: rep.prune_retained(c, months=months, positions=pos))
        if any(removed.values()):
            logger.info("retention (%d months): deleted here %s", months, removed)
