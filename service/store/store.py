"""``Store``: the one owner of persistence (SQLite in WAL mode, one writer thread).

Per-frame rows (gaze, attention) are queued and committed in batches by
:class:`~gazetable.service.store.writer.StoreWriter`; operations that return ids or must be
durable at once (a session's start and end, child parameters, erasure) run synchronously on
the same thread. A writing store locks its data directory, migrates the schema and marks
sessions a crash left ``running`` as ``interrupted``. Reads use their own connection, so the
web layer never waits for the writer (WAL lets both proceed).
"""

from __future__ import annotations

import contextlib
import datetime as _dt
import json
import logging
import sqlite3
import threading
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any, Literal

from gazetable.core.types import AttentionEstimate, Cue, Episode, GazeRay, Marker, TableObject
from gazetable.service.store import audit, queries
from gazetable.service.store.lock import DataDirLock, StoreError
from gazetable.service.store.schema import SchemaError, migrate, schema_version, SCHEMA_VERSION
from gazetable.service.store.writer import StoreWriter, describe, is_fatal

logger = logging.getLogger(__name__)

DB_NAME = "gazetable.db"
SessionEnd = Literal["finished", "interrupted"]

_GAZE_SQL = ("INSERT INTO gaze_samples VALUES (?,?,?,?,?,?,?,?,?,?,?,?,?,?,?,?,?,?,?,?,?,?)")
_ATT_SQL = "INSERT INTO attention VALUES (?,?,?,?,?,?,?)"
_EP_SQL = ("INSERT INTO episodes (session_id, kind, target, start_ns, end_ns, duration_s, mean_posterior,"
           " cue_id, latency_s, success, caption) VALUES (?,?,?,?,?,?,?,?,?,?,?)")
_MARK_SQL = "INSERT INTO markers (session_id, t_ns, kind, source, note, target_id) VALUES (?,?,?,?,?,?)"
_CUE_SQL = "INSERT INTO cues (session_id, t_ns, who, target_id, cue_id) VALUES (?,?,?,?,?)"
_OBJ_SQL = "INSERT OR REPLACE INTO objects VALUES (?,?,?,?,?,?)"
_LABEL_SQL = "INSERT INTO labels (session_id, object_id, label, t_ns, source) VALUES (?,?,?,?,?)"


def _now_iso() -> str:
    return _dt.datetime.now(_dt.timezone.utc).astimezone().isoformat(timespec="seconds")


def _v3(v: tuple[float, float, float] | None) -> tuple[float | None, float | None, float | None]:
    return (None, None, None) if v is None else (float(v[0]), float(v[1]), float(v[2]))


def gaze_row(session_id: int, g: GazeRay) -> tuple[Any, ...]:
    """One ``gaze_samples`` row from a GazeRay (column order of the schema)."""
    return (session_id, int(g.t_ns), *_v3(g.origin_mm), *_v3(g.direction), float(g.confidence), g.sensor_id,
            g.source, *_v3(g.left_direction), *_v3(g.right_direction), *_v3(g.head_direction),
            float(g.head_yaw_deg), g.reason)


class Store:
    """The gazetable database at ``path`` (``<data_dir>/gazetable.db`` by convention).

    Args:
        path: the database file; its folder is the data directory (locked while writing).
        readonly: open for reading only (no lock, no writer, no crash recovery).
        commit_interval_s: the longest time a queued row waits for its commit (<= 1 s).
        max_page_count: cap the database size in pages (a quota; tests use it to fill the "disk").
        on_fatal: called once, from the writer thread, with a message when writing becomes
            impossible (full or read-only disk).
    """

    def __init__(self, path: str | Path, *, readonly: bool = False, commit_interval_s: float = 0.25,
                 max_page_count: int | None = None, on_fatal: Callable[[str], None] | None = None) -> None:
        self.path = Path(path)
        self.readonly = readonly
        self._fatal_callbacks: list[Callable[[str], None]] = [on_fatal] if on_fatal else []
        self._lock: DataDirLock | None = None
        self._writer: StoreWriter | None = None
        self._read_lock = threading.Lock()
        self.recovered_sessions: list[int] = []
        if readonly:
            if not self.path.is_file():
                raise StoreError(f"{self.path}: no database here")
            self._reader = self._open_reader()
            found = schema_version(self._reader)
            if found > SCHEMA_VERSION:
                raise StoreError(f"{self.path}: database schema version {found} is newer than this "
                                 f"gazetable understands ({SCHEMA_VERSION}); upgrade gazetable")
            return
        self._lock = DataDirLock(self.path.parent).acquire()
        try:
            self._writer = StoreWriter(lambda: self._open_writer(max_page_count), path=self.path,
                                       commit_interval_s=commit_interval_s, on_fatal=self._fatal)
            self._reader = self._open_reader()
            self.recovered_sessions = self._writer.call(self._recover)
        except BaseException:
            self.close()
            raise
        if self.recovered_sessions:
            logger.warning("%s: session(s) %s were left running by a crash; marked interrupted",
                           self.path, self.recovered_sessions)

    # -- connections ---------------------------------------------------------------------------
    def _open_writer(self, max_page_count: int | None) -> sqlite3.Connection:
        try:
            conn = sqlite3.connect(self.path, isolation_level=None, timeout=5.0)
            conn.execute("PRAGMA journal_mode=WAL")
            conn.execute("PRAGMA synchronous=NORMAL")  # WAL + NORMAL: durable at checkpoints, no fsync per commit
            conn.execute("PRAGMA foreign_keys=ON")
            migrate(conn, source=str(self.path))
            if max_page_count is not None:
                conn.execute(f"PRAGMA max_page_count = {int(max_page_count)}")
            return conn
        except SchemaError as exc:
            raise StoreError(str(exc)) from None
        except sqlite3.DatabaseError as exc:
            if is_fatal(exc):
                raise StoreError(describe(exc, self.path)) from None
            raise StoreError(f"{self.path}: not a usable gazetable database ({exc})") from None

    def _open_reader(self) -> sqlite3.Connection:
        uri = f"file:{self.path}?mode=ro" if self.readonly else f"file:{self.path}"
        try:
            conn = sqlite3.connect(uri, uri=True, isolation_level=None, check_same_thread=False, timeout=5.0)
            conn.execute("PRAGMA query_only=ON")
            conn.execute("SELECT count(*) FROM sqlite_master").fetchone()
        except sqlite3.DatabaseError as exc:
            raise StoreError(f"{self.path}: cannot read database ({exc})") from None
        conn.row_factory = sqlite3.Row
        return conn

    def _recover(self, conn: sqlite3.Connection) -> list[int]:
        ids = [r[0] for r in conn.execute("SELECT id FROM sessions WHERE state='running'")]
        if ids:
            # The last stored sample is the best estimate of when the crash happened.
            conn.execute("UPDATE sessions SET state='interrupted', ended=?, stop_reason=?, "
                         "end_ns=COALESCE((SELECT max(t_ns) FROM gaze_samples g WHERE g.session_id=sessions.id),"
                         " start_ns) WHERE state='running'",
                         (_now_iso(), "the service stopped unexpectedly (found running at start-up)"))
        return ids

    def _fatal(self, message: str) -> None:
        for cb in list(self._fatal_callbacks):
            cb(message)

    def add_fatal_callback(self, cb: Callable[[str], None]) -> None:
        """Also call ``cb(message)`` when writing becomes impossible (the daemon stops on it)."""
        self._fatal_callbacks.append(cb)

    @property
    def writer(self) -> StoreWriter:
        if self._writer is None:
            raise StoreError(f"{self.path}: store not open for writing (read-only or closed)")
        return self._writer

    def writer_stats(self) -> dict[str, Any] | None:
        """Rows written/dropped/bad, commits, queue depth, failure; ``None`` when not writing."""
        return None if self._writer is None else self._writer.stats()

    @property
    def failure(self) -> str | None:
        return self._writer.failure if self._writer else None

    # -- per-frame writes (queued) -------------------------------------------------------------
    def add_gaze(self, session_id: int, ray: GazeRay) -> bool:
        return self.writer.put(_GAZE_SQL, gaze_row(session_id, ray))

    def add_attention(self, session_id: int, a: AttentionEstimate) -> bool:
        return self.writer.put(_ATT_SQL, (session_id, int(a.t_ns), a.map_target, float(a.map_probability),
                                          a.sensor_id, float(a.gaze_confidence), json.dumps(a.posterior)))

    def add_episode(self, session_id: int, e: Episode) -> bool:
        return self.writer.put(_EP_SQL, (session_id, e.kind, e.target, int(e.start_ns), int(e.end_ns),
                                         float(e.duration_s), float(e.mean_posterior), e.cue_id, e.latency_s,
                                         None if e.success is None else int(e.success), e.caption))

    def add_marker(self, session_id: int, m: Marker) -> bool:
        return self.writer.put(_MARK_SQL, (session_id, int(m.t_ns), m.kind, m.source, m.note, m.target_id))

    def add_cue(self, session_id: int, c: Cue) -> bool:
        return self.writer.put(_CUE_SQL, (session_id, int(c.t_ns), c.who, c.target_id, c.cue_id))

    def upsert_object(self, session_id: int, o: TableObject) -> bool:
        return self.writer.put(_OBJ_SQL, (session_id, o.object_id, o.kind, o.label, int(o.last_seen_ns),
                                          json.dumps(o.to_dict())))

    def add_label(self, session_id: int, object_id: str, label: str, *, source: str = "api") -> bool:
        """A therapist's (re)labelling of an object; the history is kept in ``labels``."""
        return self.writer.put(_LABEL_SQL, (session_id, object_id, label, time.monotonic_ns(), source))

    def flush(self, *, timeout_s: float = 10.0) -> None:
        """Block until every queued row is committed (reads then see them)."""
        self.writer.flush(timeout_s=timeout_s)

    # -- synchronous writes --------------------------------------------------------------------
    def ensure_child(self, code: str) -> int:
        """The id of the child with pseudonymous ``code``, created when new."""
        if not code or len(code) > 32 or not code.replace("-", "").replace("_", "").isalnum():
            raise ValueError(f"child code {code!r}: use 1-32 letters, digits, '-' or '_' (no names)")

        def op(conn: sqlite3.Connection) -> int:
            conn.execute("INSERT OR IGNORE INTO children (code, created) VALUES (?, ?)", (code, _now_iso()))
            return int(conn.execute("SELECT id FROM children WHERE code=?", (code,)).fetchone()[0])
        return self.writer.call(op)

    def start_session(self, *, table_id: str = "", child_code: str | None = None,
                      config: dict[str, Any] | None = None, rig: dict[str, Any] | None = None,
                      start_ns: int | None = None) -> int:
        """A new ``running`` session; returns its id."""
        child_id = self.ensure_child(child_code) if child_code else None
        t0 = time.monotonic_ns() if start_ns is None else start_ns
        cfg, rg = json.dumps(config or {}, default=str), json.dumps(rig or {}, default=str)

        def op(conn: sqlite3.Connection) -> int:
            cur = conn.execute("INSERT INTO sessions (child_id, table_id, started, start_ns, state, config_json,"
                               " rig_json) VALUES (?,?,?,?, 'running', ?, ?)",
                               (child_id, table_id, _now_iso(), t0, cfg, rg))
            return int(cur.lastrowid)
        sid = self.writer.call(op)
        logger.info("session %d started (table %s, child %s)", sid, table_id or "-", child_code or "-")
        return sid

    def end_session(self, session_id: int, *, state: SessionEnd = "finished", reason: str = "",
                    end_ns: int | None = None) -> None:
        """Mark a session ended after committing its queued rows."""
        t1 = time.monotonic_ns() if end_ns is None else end_ns
        self.writer.call(lambda conn: conn.execute(
            "UPDATE sessions SET state=?, ended=?, end_ns=?, stop_reason=? WHERE id=?",
            (state, _now_iso(), t1, reason, session_id)))
        logger.info("session %d %s%s", session_id, state, f": {reason}" if reason else "")

    def set_child_param(self, code: str, key: str, value_json: str) -> None:
        """Store a per-child parameter (e.g. ``gaze_calibration``) as JSON text."""
        json.loads(value_json)  # refuse what is not JSON before it reaches the database
        child_id = self.ensure_child(code)
        self.writer.call(lambda conn: conn.execute(
            "INSERT OR REPLACE INTO child_params VALUES (?,?,?,?)", (child_id, key, value_json, _now_iso())))

    def add_calibration(self, *, rig: dict[str, Any], rms_px: dict[str, float], note: str = "",
                        who: str | None = None) -> int:
        """Keep a rig calibration, with its audit row (``who``: the caller's account; by default
        the OS user running this process)."""
        def op(conn: sqlite3.Connection) -> int:
            cur = conn.execute("INSERT INTO calibrations (created, rig_json, rms_json, note) VALUES (?,?,?,?)",
                               (_now_iso(), json.dumps(rig, default=str), json.dumps(rms_px), note))
            cid = int(cur.lastrowid)
            audit.insert(conn, who=who or audit.local_who(), action="calibrated",
                         detail=f"rig calibration {cid}: {', '.join(sorted(rms_px))}")
            return cid
        return self.writer.call(op)

    def add_correction(self, session_id: int, *, t_ns: int, user: str, kind: Literal["wrong", "was"],
                       system_target: str, target: str | None = None, live: bool = False, note: str = "") -> int:
        """A therapist's correction of the decision at ``t_ns``; returns its id (ids keep the order
        in which corrections arrived, also from two therapists at once)."""
        def op(conn: sqlite3.Connection) -> int:
            cur = conn.execute("INSERT INTO corrections (session_id, t_ns, created, user, kind, system_target, target,"
                               " live, note) VALUES (?,?,?,?,?,?,?,?,?)",
                               (session_id, int(t_ns), _now_iso(), user, kind, system_target, target, int(live), note))
            return int(cur.lastrowid)
        return self.writer.call(op)

    def add_note(self, session_id: int, *, user: str, text: str) -> int:
        def op(conn: sqlite3.Connection) -> int:
            cur = conn.execute("INSERT INTO notes (session_id, created, user, text) VALUES (?,?,?,?)",
                               (session_id, _now_iso(), user, text))
            return int(cur.lastrowid)
        return self.writer.call(op)

    def put_summary(self, session_id: int, *, html: str, pdf: bytes, indices: dict[str, Any]) -> None:
        """The session's summary (replacing an earlier one, e.g. after a later correction)."""
        self.writer.call(lambda conn: conn.execute(
            "INSERT OR REPLACE INTO summaries VALUES (?,?,?,?,?)",
            (session_id, _now_iso(), html, sqlite3.Binary(pdf), json.dumps(indices))))

    def erase_child(self, code: str, *, who: str, detail: str = "") -> dict[str, int]:
        """Remove a child and every row of theirs; returns rows removed per table. The audit row
        of the erasure (``who``, the counts and ``detail``, no data of the child) commits with it."""
        def op(conn: sqlite3.Connection) -> dict[str, int]:
            removed = queries.erase_child(conn, code)
            counts = ", ".join(f"{k} {v}" for k, v in removed.items() if v)
            audit.insert(conn, who=who, action="erased", child_code=code,
                         detail="; ".join(x for x in (counts, detail) if x))
            return removed
        return self.writer.call(op)

    def add_audit(self, *, who: str, action: str, child_code: str | None = None, session_id: int | None = None,
                  detail: str = "") -> int:
        """Record an access to children's data (durable when this returns); see :mod:`.audit`.

        A read-only store (a command beside the running service) writes the row on a connection
        of its own; SQLite serialises it with the service's writer.
        """
        def op(conn: sqlite3.Connection) -> int:
            return audit.insert(conn, who=who, action=action, child_code=child_code, session_id=session_id,
                                detail=detail)
        if self._writer is not None or not self.readonly:
            return self.writer.call(op)
        try:
            with contextlib.closing(sqlite3.connect(self.path, timeout=5.0, isolation_level=None)) as conn:
                conn.execute("BEGIN IMMEDIATE")
                row_id = op(conn)
                conn.execute("COMMIT")
                return row_id
        except sqlite3.Error as exc:
            raise StoreError(f"{self.path}: cannot write the audit row ({exc}); "
                             "a database from before the audit log is migrated by starting the service once") from None

    # -- reads ---------------------------------------------------------------------------------
    def _read(self, fn: Callable[..., Any], *args: Any, **kw: Any) -> Any:
        with self._read_lock:
            return fn(self._reader, *args, **kw)

    def get_child_param(self, code: str, key: str) -> str | None:
        return self._read(queries.child_param, code, key)

    def list_children(self) -> list[dict[str, Any]]:
        return self._read(queries.list_children)

    def list_sessions(self, *, child_code: str | None = None) -> list[dict[str, Any]]:
        return self._read(queries.list_sessions, child_code=child_code)

    def session(self, session_id: int) -> dict[str, Any] | None:
        return self._read(queries.session_detail, session_id)

    def gaze_samples(self, session_id: int) -> list[GazeRay]:
        return self._read(queries.gaze_samples, session_id)

    def gaze_arrays(self, session_id: int) -> dict[str, Any]:
        return self._read(queries.gaze_arrays, session_id)

    def attention(self, session_id: int) -> list[AttentionEstimate]:
        return self._read(queries.attention, session_id)

    def episodes(self, session_id: int) -> list[Episode]:
        return self._read(queries.episodes, session_id)

    def markers(self, session_id: int) -> list[Marker]:
        return self._read(queries.markers, session_id)

    def cues(self, session_id: int) -> list[Cue]:
        return self._read(queries.cues, session_id)

    def objects(self, session_id: int) -> list[TableObject]:
        return self._read(queries.objects, session_id)

    def calibrations(self) -> list[dict[str, Any]]:
        return self._read(queries.calibrations)

    def corrections(self, session_id: int) -> list[dict[str, Any]]:
        return self._read(queries.corrections, session_id)

    def attention_at(self, session_id: int, t_ns: int) -> str | None:
        return self._read(queries.attention_at, session_id, t_ns)

    def time_range(self, session_id: int) -> tuple[int, int] | None:
        return self._read(queries.time_range, session_id)

    def notes(self, session_id: int) -> list[dict[str, Any]]:
        return self._read(queries.notes, session_id)

    def summary(self, session_id: int) -> dict[str, Any] | None:
        return self._read(queries.summary, session_id)

    def summary_indices(self) -> dict[int, dict[str, Any]]:
        return self._read(queries.summary_indices)

    def count(self, table: str, session_id: int) -> int:
        return self._read(queries.count, table, session_id)

    def audit_log(self, *, child_code: str | None = None, since_s: float | None = None,
              limit: int | None = None) -> list[dict[str, Any]]:
        """Audit rows, oldest first (see :func:`.audit.rows`)."""
        return self._read(audit.rows, child_code=child_code, since_s=since_s, limit=limit)

    # -- lifetime ------------------------------------------------------------------------------
    def close(self) -> None:
        """Commit what is queued, stop the writer, release the lock. Safe to call twice."""
        if self._writer is not None:
            self._writer.close()
            self._writer = None
        reader = getattr(self, "_reader", None)
        if reader is not None:
            reader.close()
            self._reader = None  # type: ignore[assignment]
        if self._lock is not None:
            self._lock.release()
            self._lock = None

    def __enter__(self) -> "Store":
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def open_store(data_dir: str | Path, **kw: Any) -> Store:
    """The store of a data directory (``<data_dir>/gazetable.db``)."""
    return Store(Path(data_dir) / DB_NAME, **kw)
