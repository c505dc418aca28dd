"""The clinic store's operations beyond replication: erasure, retention, replication status, and
the reads of the clinic's pages (plain functions on a psycopg connection, like the store's)."""

from __future__ import annotations

import logging
from typing import Any

import psycopg
from psycopg import sql
from psycopg.rows import dict_row

from gazetable.service.clinic import pgschema
from gazetable.service.clinic.pg import SCHEMA
from gazetable.service.clinic.sqlpg import erase_statements
from gazetable.service.store.replicated import REPLICATED

logger = logging.getLogger(__name__)

RETENTION_KEY = "retention_months"
S = SCHEMA


def erase_child(conn: psycopg.Connection, code: str, *, who: str, origin: str) -> dict[str, int]:
    """Delete a child's rows in every table of the clinic store and record the tombstone that the
    tables apply at their next connection (inside the caller's transaction); rows deleted per table."""
    conn.execute(f"INSERT INTO {S}.tombstones (child_code, who, origin) VALUES (%s, %s, %s) "
                 "ON CONFLICT (child_code) DO NOTHING", (code, who, origin))
    removed = {}
    names = [r.name for r in REPLICATED if r.erasable] + ["children"]
    for name, stmt in zip(names, erase_statements()):
        removed[name] = conn.execute(stmt, (code,)).rowcount
    logger.info("clinic store: child %s erased (%s by %s): %s", code, origin, who, removed)
    return removed


def retention_months(conn: psycopg.Connection) -> int | None:
    row = conn.execute(f"SELECT value FROM {S}.clinic_meta WHERE key = %s", (RETENTION_KEY,)).fetchone()
    return int(row[0]) if row and int(row[0]) > 0 else None


def set_retention(conn: psycopg.Connection, months: int | None) -> None:
    conn.execute(f"INSERT INTO {S}.clinic_meta VALUES (%s, %s) ON CONFLICT (key) DO UPDATE SET value = EXCLUDED.value",
                 (RETENTION_KEY, str(int(months or 0))))


def apply_retention(conn: psycopg.Connection) -> dict[str, int]:
    """Delete the gaze-rate rows (``retained`` tables) of sessions started more than the clinic's
    retention period ago; sessions, episodes, markers and the rest stay. Rows deleted per table."""
    months = retention_months(conn)
    if months is None:
        return {}
    out = {}
    for spec in REPLICATED:
        if spec.retained:
            out[spec.name] = conn.execute(sql.SQL(
                "DELETE FROM {} r USING {}.sessions s WHERE s.table_id = r.table_id AND s.local_id = r.session_id "
                "AND s.started::timestamptz < now() - make_interval(months => %s)").format(
                sql.Identifier(S, spec.name), sql.Identifier(S)), (months,)).rowcount
    conn.execute(f"INSERT INTO {S}.clinic_meta VALUES ('retention_applied', now()::text) "
                 "ON CONFLICT (key) DO UPDATE SET value = EXCLUDED.value")
    logger.info("clinic store retention (%d months): deleted %s", months, out)
    return out


def retention_due(conn: psycopg.Connection, *, every_s: float) -> bool:
    """Whether the clinic's retention has not run for ``every_s`` seconds (and a period is set)."""
    row = conn.execute(f"SELECT value::timestamptz < now() - make_interval(secs => %s) FROM {S}.clinic_meta "
                       "WHERE key = 'retention_applied'", (every_s,)).fetchone()
    return retention_months(conn) is not None and (row is None or bool(row[0]))


def status(conn: psycopg.Connection) -> list[dict[str, Any]]:
    """Each table's replication: host, last contact and batch, rows waiting at its last contact,
    lag (seconds since it last had nothing left to send; 0 when caught up), pause reason."""
    with conn.cursor(row_factory=dict_row) as cur:
        return cur.execute(
            f"SELECT table_id, host, last_seen, last_batch, backlog_rows, rows_received, paused, "
            "extract(epoch FROM now() - last_seen) AS seen_age_s, "
            "CASE WHEN backlog_rows = 0 THEN 0 ELSE extract(epoch FROM now() - coalesce(caught_up, first_seen)) "
            f"END AS lag_s FROM {S}.tables ORDER BY table_id").fetchall()


# -- the clinic's pages ------------------------------------------------------------------------------
def children(conn: psycopg.Connection) -> list[dict[str, Any]]:
    """Every child with sessions counted over all tables, and where they were seen."""
    with conn.cursor(row_factory=dict_row) as cur:
        return cur.execute(
            f"SELECT c.code, c.first_table, c.registered, count(s.local_id) AS sessions, "
            f"max(s.started) AS last_session, coalesce(array_agg(DISTINCT s.table_id) FILTER (WHERE s.table_id "
            f"IS NOT NULL), '{{}}') AS tables FROM {S}.children c LEFT JOIN {S}.sessions s ON s.child_code = c.code "
            "GROUP BY c.code ORDER BY c.code").fetchall()


def child_sessions(conn: psycopg.Connection, code: str) -> list[dict[str, Any]]:
    """A child's sessions at every table, oldest first, with the per-session indices (share of
    attention on each target, episodes by kind)."""
    with conn.cursor(row_factory=dict_row) as cur:
        sessions = cur.execute(
            f"SELECT table_id, local_id AS session_id, started, ended, state, stop_reason, server_seq FROM {S}.sessions "
            "WHERE child_code = %s ORDER BY started, table_id, local_id", (code,)).fetchall()
        shares = cur.execute(
            f"SELECT table_id, session_id, map_target, count(*) AS n FROM {S}.attention WHERE child_code = %s "
            "GROUP BY 1, 2, 3", (code,)).fetchall()
        kinds = cur.execute(
            f"SELECT table_id, session_id, kind, count(*) AS n, sum(duration_s) AS seconds FROM {S}.episodes "
            "WHERE child_code = %s GROUP BY 1, 2, 3", (code,)).fetchall()
    by: dict[tuple[str, int], dict[str, Any]] = {(s["table_id"], s["session_id"]): s for s in sessions}
    for s in sessions:
        s.update(attention={}, episodes={}, attention_frames=0)
    for r in shares:
        s = by.get((r["table_id"], r["session_id"]))
        if s is not None:
            s["attention"][r["map_target"]] = int(r["n"])
            s["attention_frames"] += int(r["n"])
    for r in kinds:
        s = by.get((r["table_id"], r["session_id"]))
        if s is not None:
            s["episodes"][r["kind"]] = {"count": int(r["n"]), "seconds": float(r["seconds"] or 0.0)}
    for s in sessions:
        n = s["attention_frames"] or 1
        s["attention"] = {k: round(v / n, 4) for k, v in sorted(s["attention"].items())}
    return sessions


def session_detail(conn: psycopg.Connection, table_id: str, session_id: int) -> dict[str, Any] | None:
    """One session of one table: its row, row counts per replicated table, episodes and markers."""
    with conn.cursor(row_factory=dict_row) as cur:
        row = cur.execute(f"SELECT table_id, local_id AS session_id, child_code, started, ended, state, stop_reason "
                          f"FROM {S}.sessions WHERE table_id = %s AND local_id = %s", (table_id, session_id)).fetchone()
        if row is None:
            return None
        row["counts"] = {}
        for spec in REPLICATED:  # (a summary's local id is its session's id: it has no session_id column)
            if spec.child == "session" and "session_id" in dict(pgschema.reference_columns()[spec.name]):
                row["counts"][spec.name] = cur.execute(sql.SQL(
                    "SELECT count(*) AS n FROM {} WHERE table_id = %s AND session_id = %s").format(
                    sql.Identifier(S, spec.name)), (table_id, session_id)).fetchone()["n"]
        row["summary"] = cur.execute(f"SELECT count(*) > 0 AS has FROM {S}.summaries WHERE table_id = %s AND "
                                     "local_id = %s", (table_id, session_id)).fetchone()["has"]
        row["episodes"] = cur.execute(
            f"SELECT kind, target, start_ns, end_ns, duration_s, caption FROM {S}.episodes WHERE table_id = %s AND "
            "session_id = %s ORDER BY start_ns", (table_id, session_id)).fetchall()
        row["markers"] = cur.execute(
            f"SELECT t_ns, kind, source, note FROM {S}.markers WHERE table_id = %s AND session_id = %s ORDER BY t_ns",
            (table_id, session_id)).fetchall()
    return row
