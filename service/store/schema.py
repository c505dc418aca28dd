"""The store's schema and its migrations, versioned with ``PRAGMA user_version``.

Each entry of :data:`MIGRATIONS` moves the database one version up and runs in one
transaction, so a crash mid-migration leaves the old version intact. A database written by a
newer gazetable (a higher ``user_version``) is refused rather than misread.
"""

from __future__ import annotations

import logging
import sqlite3
from collections.abc import Sequence

logger = logging.getLogger(__name__)


class SchemaError(RuntimeError):
    """A database this gazetable cannot use (newer schema, failed migration)."""


_V1 = """
CREATE TABLE children (
    id INTEGER PRIMARY KEY,
    code TEXT NOT NULL UNIQUE,            -- pseudonymous; no names are stored
    created TEXT NOT NULL,
    note TEXT NOT NULL DEFAULT ''
);
CREATE TABLE child_params (
    child_id INTEGER NOT NULL REFERENCES children(id) ON DELETE CASCADE,
    key TEXT NOT NULL,
    value_json TEXT NOT NULL,
    updated TEXT NOT NULL,
    PRIMARY KEY (child_id, key)
);
CREATE TABLE sessions (
    id INTEGER PRIMARY KEY,
    child_id INTEGER REFERENCES children(id) ON DELETE CASCADE,
    table_id TEXT NOT NULL DEFAULT '',
    started TEXT NOT NULL,
    ended TEXT,
    start_ns INTEGER NOT NULL,
    end_ns INTEGER,
    state TEXT NOT NULL CHECK (state IN ('running', 'finished', 'interrupted')),
    stop_reason TEXT NOT NULL DEFAULT '',
    config_json TEXT NOT NULL DEFAULT '{}',
    rig_json TEXT NOT NULL DEFAULT '{}'
);
CREATE TABLE calibrations (
    id INTEGER PRIMARY KEY,
    created TEXT NOT NULL,
    rig_json TEXT NOT NULL,
    rms_json TEXT NOT NULL,               -- {sensor_id: rms_px}
    note TEXT NOT NULL DEFAULT ''
);
CREATE TABLE objects (
    session_id INTEGER NOT NULL REFERENCES sessions(id) ON DELETE CASCADE,
    object_id TEXT NOT NULL,
    kind TEXT NOT NULL,
    label TEXT NOT NULL,
    last_seen_ns INTEGER NOT NULL,
    data_json TEXT NOT NULL,              -- the TableObject wire dict
    PRIMARY KEY (session_id, object_id)
);
CREATE TABLE labels (
    id INTEGER PRIMARY KEY,
    session_id INTEGER NOT NULL REFERENCES sessions(id) ON DELETE CASCADE,
    object_id TEXT NOT NULL,
    label TEXT NOT NULL,
    t_ns INTEGER NOT NULL,
    source TEXT NOT NULL DEFAULT 'api'
);
CREATE TABLE gaze_samples (
    session_id INTEGER NOT NULL REFERENCES sessions(id) ON DELETE CASCADE,
    t_ns INTEGER NOT NULL,
    ox REAL, oy REAL, oz REAL,
    dx REAL, dy REAL, dz REAL,
    confidence REAL NOT NULL,
    sensor_id TEXT NOT NULL,
    source TEXT NOT NULL,
    lx REAL, ly REAL, lz REAL,
    rx REAL, ry REAL, rz REAL,
    hx REAL, hy REAL, hz REAL,
    head_yaw_deg REAL NOT NULL,
    reason TEXT NOT NULL
);
CREATE INDEX gaze_by_session ON gaze_samples (session_id, t_ns);
CREATE TABLE attention (
    session_id INTEGER NOT NULL REFERENCES sessions(id) ON DELETE CASCADE,
    t_ns INTEGER NOT NULL,
    map_target TEXT NOT NULL,
    map_probability REAL NOT NULL,
    sensor_id TEXT NOT NULL,
    gaze_confidence REAL NOT NULL,
    posterior_json TEXT NOT NULL
);
CREATE INDEX attention_by_session ON attention (session_id, t_ns);
CREATE TABLE episodes (
    id INTEGER PRIMARY KEY,
    session_id INTEGER NOT NULL REFERENCES sessions(id) ON DELETE CASCADE,
    kind TEXT NOT NULL,
    target TEXT NOT NULL,
    start_ns INTEGER NOT NULL,
    end_ns INTEGER NOT NULL,
    duration_s REAL NOT NULL,
    mean_posterior REAL NOT NULL,
    cue_id TEXT,
    latency_s REAL,
    success INTEGER,
    caption TEXT NOT NULL
);
CREATE INDEX episodes_by_session ON episodes (session_id, start_ns);
CREATE TABLE markers (
    id INTEGER PRIMARY KEY,
    session_id INTEGER NOT NULL REFERENCES sessions(id) ON DELETE CASCADE,
    t_ns INTEGER NOT NULL,
    kind TEXT NOT NULL,
    source TEXT NOT NULL,
    note TEXT NOT NULL,
    target_id TEXT
);
CREATE INDEX markers_by_session ON markers (session_id, t_ns);
CREATE TABLE cues (
    id INTEGER PRIMARY KEY,
    session_id INTEGER NOT NULL REFERENCES sessions(id) ON DELETE CASCADE,
    t_ns INTEGER NOT NULL,
    who TEXT NOT NULL,
    target_id TEXT NOT NULL,
    cue_id TEXT NOT NULL
);
CREATE INDEX cues_by_session ON cues (session_id, t_ns);
"""

# The audit log of access to children's data: who, when, what. Append-only (triggers refuse
# UPDATE and DELETE). No foreign keys: a row outlives the session or child it names (erasure
# leaves its own row, which carries the pseudonymous code and row counts, no data of the child).
_V2_AUDIT = """
CREATE TABLE audit (
    id INTEGER PRIMARY KEY,
    t_s REAL NOT NULL,                    -- Unix time (filtering)
    at TEXT NOT NULL,                     -- the same, local ISO time with offset (reading)
    who TEXT NOT NULL,                    -- an account name, or local:<os user> for a command
    action TEXT NOT NULL,
    child_code TEXT,
    session_id INTEGER,
    detail TEXT NOT NULL DEFAULT ''
);
CREATE INDEX audit_by_time ON audit (t_s);
CREATE INDEX audit_by_child ON audit (child_code, t_s);
CREATE TRIGGER audit_no_update BEFORE UPDATE ON audit
BEGIN SELECT RAISE(ABORT, 'the audit log is append-only'); END;
CREATE TRIGGER audit_no_delete BEFORE DELETE ON audit
BEGIN SELECT RAISE(ABORT, 'the audit log is append-only'); END;
"""

# Version 3: the therapist's side of a session: corrections of the system's decisions (supervised
# autonomy; the child's prior learns from those naming an object), free-text notes, and the
# summary written when the session stops (report HTML, PDF and the attention indices).
_V3_THERAPIST = """
CREATE TABLE corrections (
    id INTEGER PRIMARY KEY,               -- also the order two therapists' corrections arrived in
    session_id INTEGER NOT NULL REFERENCES sessions(id) ON DELETE CASCADE,
    t_ns INTEGER NOT NULL,                -- the moment corrected, on the session's clock
    created TEXT NOT NULL,                -- when the correction was made (wall clock)
    user TEXT NOT NULL,
    kind TEXT NOT NULL CHECK (kind IN ('wrong', 'was')),
    system_target TEXT NOT NULL,          -- what the system had decided at t_ns
    target TEXT,                          -- 'was': what the child looked at; NULL for 'wrong'
    live INTEGER NOT NULL,                -- 1: made during the session, at the table
    note TEXT NOT NULL DEFAULT ''
);
CREATE INDEX corrections_by_session ON corrections (session_id, id);
CREATE TABLE notes (
    id INTEGER PRIMARY KEY,
    session_id INTEGER NOT NULL REFERENCES sessions(id) ON DELETE CASCADE,
    created TEXT NOT NULL,
    user TEXT NOT NULL,
    text TEXT NOT NULL
);
CREATE INDEX notes_by_session ON notes (session_id, id);
CREATE TABLE summaries (
    session_id INTEGER PRIMARY KEY REFERENCES sessions(id) ON DELETE CASCADE,
    created TEXT NOT NULL,
    html TEXT NOT NULL,
    pdf BLOB NOT NULL,
    indices_json TEXT NOT NULL
);
"""

MIGRATIONS: tuple[str, ...] = (_V1, _V2_AUDIT, _V3_THERAPIST)
SCHEMA_VERSION = len(MIGRATIONS)


def schema_version(conn: sqlite3.Connection) -> int:
    return int(conn.execute("PRAGMA user_version").fetchone()[0])


def migrate(conn: sqlite3.Connection, *, source: str, migrations: Sequence[str] = MIGRATIONS) -> int:
    """Bring the database up to ``len(migrations)``; returns the version found before.

    ``conn`` must be in autocommit mode (``isolation_level=None``) so each step's explicit
    transaction includes the ``user_version`` bump.
    """
    found = schema_version(conn)
    latest = len(migrations)
    if found > latest:
        raise SchemaError(f"{source}: database schema version {found} is newer than this gazetable "
                          f"understands ({latest}); upgrade gazetable or use a different data directory")
    for version in range(found, latest):
        logger.info("%s: migrating schema %d -> %d", source, version, version + 1)
        try:
            conn.execute("BEGIN IMMEDIATE")
            for stmt in _statements(migrations[version]):
                conn.execute(stmt)
            conn.execute(f"PRAGMA user_version = {version + 1}")
            conn.execute("COMMIT")
        except sqlite3.Error as exc:
            if conn.in_transaction:
                conn.execute("ROLLBACK")
            raise SchemaError(f"{source}: migration to schema version {version + 1} failed: {exc}") from exc
    return found


def _statements(script: str) -> list[str]:
    """Split a script on ``;`` at statement ends (``executescript`` would commit implicitly)."""
    out, buf = [], []
    for line in script.splitlines():
        buf.append(line.split("--", 1)[0])
        joined = "\n".join(buf)
        if sqlite3.complete_statement(joined):
            if joined.strip():
                out.append(joined.strip())
            buf = []
    return out
