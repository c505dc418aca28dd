"""The clinic store's schema: the clinic's own tables by migration, and one table per replicated
store table, derived from the store's SQLite schema.

Everything lives in the PostgreSQL schema ``gazetable``. ``clinic_meta`` holds two versions:
``clinic_version`` (the number of :data:`CLINIC_MIGRATIONS` applied) and ``store_version`` (the
SQLite schema version the replicated tables were last brought to). A table replicates only when
both equal its own; otherwise replication pauses with the message of :func:`mismatch` and the
table's local work goes on. ``gazetable clinic init`` applies the migrations and adds missing
replicated tables and columns (additive: nothing is dropped or retyped).

Each replicated table carries ``table_id``, ``local_id`` (the row's id at that table),
``server_seq`` (the clinic's own order across tables, from one sequence, renewed when a row
changes) and ``child_code`` (erasure and a child's view across tables) before its own columns.
"""

from __future__ import annotations

import logging
import sqlite3
from functools import lru_cache

import psycopg
from psycopg import sql

from gazetable.service.clinic.pg import SCHEMA
from gazetable.service.store.replicated import REPLICATED, Replicated, columns
from gazetable.service.store.schema import SCHEMA_VERSION, migrate

logger = logging.getLogger(__name__)

_V1 = f"""
CREATE SCHEMA IF NOT EXISTS {SCHEMA};
CREATE TABLE {SCHEMA}.clinic_meta (key TEXT PRIMARY KEY, value TEXT NOT NULL);
CREATE SEQUENCE {SCHEMA}.clinic_order;
CREATE TABLE {SCHEMA}.tables (
    table_id TEXT PRIMARY KEY,
    install_id TEXT NOT NULL,             -- the table's store (repl_state install_id)
    host TEXT NOT NULL,
    first_seen TIMESTAMPTZ NOT NULL DEFAULT now(),
    last_seen TIMESTAMPTZ NOT NULL DEFAULT now(),
    last_batch TIMESTAMPTZ,
    caught_up TIMESTAMPTZ,                -- the last time it had nothing left to send
    backlog_rows BIGINT NOT NULL DEFAULT 0,
    rows_received BIGINT NOT NULL DEFAULT 0,
    paused TEXT                           -- why it cannot replicate (versions), or NULL
);
CREATE TABLE {SCHEMA}.positions (
    table_id TEXT NOT NULL, tbl TEXT NOT NULL, position BIGINT NOT NULL, PRIMARY KEY (table_id, tbl)
);
CREATE TABLE {SCHEMA}.children (
    code TEXT PRIMARY KEY,
    first_table TEXT NOT NULL,
    registered TIMESTAMPTZ NOT NULL DEFAULT now(),
    server_seq BIGINT NOT NULL DEFAULT nextval('{SCHEMA}.clinic_order')
);
CREATE TABLE {SCHEMA}.tombstones (
    child_code TEXT PRIMARY KEY,
    erased_at TIMESTAMPTZ NOT NULL DEFAULT now(),
    who TEXT NOT NULL,
    origin TEXT NOT NULL,                 -- the table it was erased at, or 'clinic'
    server_seq BIGINT NOT NULL DEFAULT nextval('{SCHEMA}.clinic_order')
);
CREATE FUNCTION {SCHEMA}.append_only() RETURNS trigger LANGUAGE plpgsql AS
$$ BEGIN RAISE EXCEPTION 'the audit log is append-only'; END $$;
"""

CLINIC_MIGRATIONS: tuple[str, ...] = (_V1,)
CLINIC_VERSION = len(CLINIC_MIGRATIONS)
_TYPES = {"INTEGER": "BIGINT", "REAL": "DOUBLE PRECISION", "TEXT": "TEXT", "BLOB": "BYTEA"}
_LOCK = 0x6761_7A65  # advisory lock id of schema changes ("gaze")


@lru_cache(maxsize=1)
def reference_columns() -> dict[str, list[tuple[str, str]]]:
    """Each replicated table's columns and PostgreSQL types, from the store's migrations."""
    conn = sqlite3.connect(":memory:", isolation_level=None)
    try:
        migrate(conn, source="reference schema")
        out = {}
        return {spec.name: [(c, _TYPES.get(t, "TEXT")) for c, t in columns(conn, spec.name)] for spec in REPLICATED}
    finally:
        conn.close()


def key_columns(spec: Replicated) -> tuple[str, ...]:
    return ("table_id", *(spec.key or ("local_id",)))


def versions(conn: psycopg.Connection) -> tuple[int, int]:
    """(clinic_version, store_version); (0, 0) for a database ``clinic init`` never ran on."""
    exists = conn.execute("SELECT to_regclass(%s)", (f"{SCHEMA}.clinic_meta",)).fetchone()[0]
    if exists is None:
        return 0, 0
    meta = dict(conn.execute(f"SELECT key, value FROM {SCHEMA}.clinic_meta").fetchall())
    return int(meta.get("clinic_version", 0)), int(meta.get("store_version", 0))


def mismatch(found: tuple[int, int]) -> str | None:
    """Why this gazetable cannot replicate into a clinic store at versions ``found`` (None: it can)."""
    mine = (CLINIC_VERSION, SCHEMA_VERSION)
    if found == mine:
        return None
    if found == (0, 0):
        return "the clinic store has no gazetable schema yet: run `gazetable clinic init` once"
    if found[0] > mine[0] or found[1] > mine[1]:
        return (f"the clinic store's schema (clinic {found[0]}, store {found[1]}) is newer than this table's "
                f"gazetable (clinic {mine[0]}, store {mine[1]}): upgrade gazetable on this table")
    return (f"the clinic store's schema (clinic {found[0]}, store {found[1]}) is older than this table's "
            f"gazetable (clinic {mine[0]}, store {mine[1]}): run `gazetable clinic init` with this version")


def init_clinic(conn: psycopg.Connection) -> tuple[tuple[int, int], tuple[int, int]]:
    """Apply missing migrations and bring the replicated tables up to this store schema, in one
    transaction under an advisory lock; returns the versions before and after.

    Raises:
        psycopg.Error: the database refused (rights, a newer schema: nothing is changed).
    """
    with conn.transaction():
        conn.execute("SELECT pg_advisory_xact_lock(%s)", (_LOCK,))
        before = versions(conn)
        if before[0] > CLINIC_VERSION or before[1] > SCHEMA_VERSION:
            raise psycopg.errors.FeatureNotSupported(mismatch(before) or "newer schema")
        for script in CLINIC_MIGRATIONS[before[0]:]:
            conn.execute(script)
        _sync_replicated(conn)
        conn.cursor().executemany(f"INSERT INTO {SCHEMA}.clinic_meta VALUES (%s, %s) ON CONFLICT (key) DO UPDATE "
                                  "SET value = EXCLUDED.value",
                                  [("clinic_version", str(CLINIC_VERSION)), ("store_version", str(SCHEMA_VERSION))])
    after = versions(conn)
    logger.info("clinic store schema: clinic %d -> %d, store %d -> %d", before[0], after[0], before[1], after[1])
    return before, after


def _sync_replicated(conn: psycopg.Connection) -> None:
    for spec in REPLICATED:
        name = sql.Identifier(SCHEMA, spec.name)
        cols = reference_columns()[spec.name]
        body = [sql.SQL("table_id TEXT NOT NULL"), sql.SQL("local_id BIGINT NOT NULL"),
                sql.SQL("server_seq BIGINT NOT NULL DEFAULT nextval({})").format(
                    sql.Literal(f"{SCHEMA}.clinic_order")), sql.SQL("child_code TEXT")]
        body += [sql.SQL("{} {}").format(sql.Identifier(c), sql.SQL(t)) for c, t in cols]
        body.append(sql.SQL("PRIMARY KEY ({})").format(sql.SQL(", ").join(map(sql.Identifier, key_columns(spec)))))
        conn.execute(sql.SQL("CREATE TABLE IF NOT EXISTS {} ({})").format(name, sql.SQL(", ").join(body)))
        for c, t in cols:  # columns a later store migration added
            conn.execute(sql.SQL("ALTER TABLE {} ADD COLUMN IF NOT EXISTS {} {}").format(
                name, sql.Identifier(c), sql.SQL(t)))
        indexed = ["child_code", "server_seq"] + (["table_id, session_id"] if "session_id" in dict(cols) else [])
        for what in indexed:
            conn.execute(sql.SQL("CREATE INDEX IF NOT EXISTS {} ON {} ({})").format(
                sql.Identifier(f"{spec.name}_by_{what.split(', ')[-1]}"), name,
                sql.SQL(", ").join(map(sql.Identifier, what.split(", ")))))
        if not spec.erasable:
            trig = sql.Identifier(f"{spec.name}_append_only")
            conn.execute(sql.SQL("DROP TRIGGER IF EXISTS {} ON {}").format(trig, name))
            conn.execute(sql.SQL("CREATE TRIGGER {} BEFORE UPDATE OR DELETE ON {} FOR EACH ROW EXECUTE FUNCTION "
                                 "{}.append_only()").format(trig, name, sql.Identifier(SCHEMA)))
