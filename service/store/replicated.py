"""The store's tables that replicate to the clinic store, and the local half of replication.

:data:`REPLICATED` is the one list: adding a table to replication is one line there (its name,
how its rows reach a child, and whether rows change after they are written). A row's identity
at the clinic is (table id, ``local_id``): the SQLite row id, or the natural key of a table
whose rows are replaced. Append-only tables are read past a per-table position (row ids only
grow); tables whose rows change (``mutable``) are tracked by triggers into ``repl_dirty``, made
here from the list when the store opens (seeded with the rows already there). Positions, the
installation id and the clinic's tombstone position live in ``repl_state``; erased children in
``tombstones`` (a code erased here or at the clinic is never reused by this table).

SQLite gives a new row the largest row id + 1, so deleting the newest rows (an erasure, the
retention) would hand their ids out again below the position: :func:`clamp_positions` lowers
each position to the table's largest id after such a delete, and records the clamp for the clinic.
"""

from __future__ import annotations

import datetime as _dt
import sqlite3
from dataclasses import dataclass
from typing import Any, Literal

ChildLink = Literal["session", "child_id", "child_code", "none"]


@dataclass(frozen=True, slots=True)
class Replicated:
    """One replicated table.

    Args:
        name: the SQLite table (the clinic store's table of the same name).
        child: how a row names its child: through ``session_id``, ``child_id``, its own
            ``child_code`` column, or not at all.
        key: natural key columns for tables whose rows are replaced (INSERT OR REPLACE gives the
            new row a new row id); empty: the row id.
        mutable: rows are updated or replaced after insertion (tracked by triggers).
        erasable: deleted with an erased child and refused afterwards (the audit log is not).
        retained: gaze-rate rows that the clinic's retention period deletes (summaries stay).
    """

    name: str
    child: ChildLink
    key: tuple[str, ...] = ()
    mutable: bool = False
    erasable: bool = True
    retained: bool = False


REPLICATED: tuple[Replicated, ...] = (
    Replicated("sessions", child="child_id", mutable=True),
    Replicated("child_params", child="child_id", key=("child_id", "key"), mutable=True),
    Replicated("calibrations", child="none"),
    Replicated("gaze_samples", child="session", retained=True),
    Replicated("attention", child="session", retained=True),
    Replicated("episodes", child="session"),
    Replicated("markers", child="session"),
    Replicated("cues", child="session"),
    Replicated("objects", child="session", key=("session_id", "object_id"), mutable=True),
    Replicated("labels", child="session"),
    Replicated("corrections", child="session"),
    Replicated("notes", child="session"),
    Replicated("summaries", child="session", mutable=True),  # its row id is the session's id
    Replicated("audit", child="child_code", erasable=False),
)
BY_NAME = {r.name: r for r in REPLICATED}


def install_triggers(conn: sqlite3.Connection) -> None:
    """Triggers of every mutable table that lacks them, seeding ``repl_dirty`` with its rows
    (inside the caller's transaction)."""
    have = {r[0] for r in conn.execute("SELECT name FROM sqlite_master WHERE type='trigger'")}
    for spec in REPLICATED:
        if not spec.mutable or f"repl_{spec.name}_ins" in have:
            continue
        for event in ("INSERT", "UPDATE"):
            conn.execute(f"CREATE TRIGGER repl_{spec.name}_{event[:3].lower()} AFTER {event} ON {spec.name} "
                         f"BEGIN INSERT INTO repl_dirty (tbl, row_id) VALUES ('{spec.name}', NEW.rowid); END")
        reseed_dirty(conn, spec)


def reseed_dirty(conn: sqlite3.Connection, spec: Replicated) -> None:
    """Mark every row of a mutable table to be sent again (a new clinic store, or one restored)."""
    conn.execute(f"INSERT INTO repl_dirty (tbl, row_id) SELECT '{spec.name}', rowid FROM {spec.name} ORDER BY rowid")


# Columns every clinic table has of its own: a store column of one of these names (sessions'
# table_id, the audit log's child_code) is carried by the clinic's.
RESERVED = ("table_id", "local_id", "server_seq", "child_code")


def columns(conn: sqlite3.Connection, table: str) -> list[tuple[str, str]]:
    """The columns (name, declared type) a replicated row carries: all but an ``INTEGER PRIMARY
    KEY`` (the row id) and the :data:`RESERVED` names."""
    info = conn.execute(f"PRAGMA table_info({table})").fetchall()
    rowid_alias = sum(x[5] > 0 for x in info) == 1
    return [(r[1], str(r[2]).upper()) for r in info
            if r[1] not in RESERVED and not (rowid_alias and r[5] == 1 and str(r[2]).upper() == "INTEGER")]


def _child_sql(spec: Replicated) -> tuple[str, str]:
    """The child-code expression and the joins it needs."""
    if spec.child == "session":
        return "c.code", "LEFT JOIN sessions s ON s.id=t.session_id LEFT JOIN children c ON c.id=s.child_id"
    if spec.child == "child_id":
        return "c.code", "LEFT JOIN children c ON c.id=t.child_id"
    if spec.child == "child_code":
        return "t.child_code", ""
    return "NULL", ""


def read_rows(conn: sqlite3.Connection, spec: Replicated, *, after: int | None = None,
              row_ids: list[int] | None = None, limit: int = 2000) -> list[tuple[Any, ...]]:
    """Rows as ``(local_id, child_code, *columns)``: those past row id ``after`` (append-only
    tables) or those of ``row_ids`` that still exist (mutable ones), in row id order."""
    cols = [c for c, _ in columns(conn, spec.name)]
    code, joins = _child_sql(spec)
    sql = f"SELECT t.rowid, {code}, {', '.join('t.' + c for c in cols)} FROM {spec.name} t {joins} WHERE "
    if row_ids is not None:
        sql += f"t.rowid IN ({','.join('?' * len(row_ids))}) ORDER BY t.rowid"
        return conn.execute(sql, row_ids).fetchall()
    return conn.execute(sql + "t.rowid > ? ORDER BY t.rowid LIMIT ?", (int(after or 0), int(limit))).fetchall()


def dirty(conn: sqlite3.Connection, *, after: int, limit: int) -> tuple[dict[str, list[int]], int]:
    """Changed rows past ``after`` by table (each row once) and the last sequence read."""
    rows = conn.execute("SELECT seq, tbl, row_id FROM repl_dirty WHERE seq > ? ORDER BY seq LIMIT ?",
                        (after, limit)).fetchall()
    out: dict[str, list[int]] = {}
    for _, tbl, row_id in rows:
        ids = out.setdefault(tbl, [])
        if row_id not in ids:
            ids.append(row_id)
    return out, (rows[-1][0] if rows else after)


# -- repl_state ---------------------------------------------------------------------------------
def state(conn: sqlite3.Connection) -> dict[str, str]:
    return {k: v for k, v in conn.execute("SELECT key, value FROM repl_state")}


def set_state(conn: sqlite3.Connection, values: dict[str, Any]) -> None:
    conn.executemany("INSERT OR REPLACE INTO repl_state VALUES (?, ?)", [(k, str(v)) for k, v in values.items()])


def drop_state(conn: sqlite3.Connection, keys: list[str]) -> None:
    conn.executemany("DELETE FROM repl_state WHERE key = ?", [(k,) for k in keys])


def positions(values: dict[str, str]) -> dict[str, int]:
    """Append-only tables' positions from :func:`state`'s values (0 when never sent)."""
    return {r.name: int(values.get(f"pos:{r.name}", 0)) for r in REPLICATED if not r.mutable}


def clamp_positions(conn: sqlite3.Connection) -> dict[str, int]:
    """After deleting rows: lower each position above its table's largest row id to that id
    (new rows reuse those ids) and record the clamp for the clinic store; returns the clamps."""
    values = state(conn)
    clamps = {}
    for name, pos in positions(values).items():
        top = int(conn.execute(f"SELECT coalesce(max(rowid), 0) FROM {name}").fetchone()[0])
        if top < pos:
            clamps[name] = top
    if clamps:
        set_state(conn, {f"pos:{n}": v for n, v in clamps.items()}
                  | {f"clamp:{n}": min(v, int(values.get(f"clamp:{n}", v))) for n, v in clamps.items()})
    return clamps


# -- tombstones ---------------------------------------------------------------------------------
def add_tombstone(conn: sqlite3.Connection, code: str, *, who: str, sent: bool) -> None:
    now = _dt.datetime.now(_dt.timezone.utc).isoformat(timespec="seconds")
    conn.execute("INSERT INTO tombstones (child_code, erased_at, who, sent) VALUES (?,?,?,?) "
                 "ON CONFLICT (child_code) DO UPDATE SET sent = max(sent, excluded.sent)", (code, now, who, int(sent)))


def erased_on(conn: sqlite3.Connection, code: str) -> str | None:
    """When the child with ``code`` was erased (None: never)."""
    row = conn.execute("SELECT erased_at FROM tombstones WHERE child_code = ?", (code,)).fetchone()
    return None if row is None else str(row[0])


def unsent_tombstones(conn: sqlite3.Connection) -> list[tuple[str, str, str]]:
    return [tuple(r) for r in conn.execute("SELECT child_code, erased_at, who FROM tombstones WHERE sent = 0")]


def mark_sent(conn: sqlite3.Connection, codes: list[str]) -> None:
    conn.executemany("UPDATE tombstones SET sent = 1 WHERE child_code = ?", [(c,) for c in codes])


def prune_retained(conn: sqlite3.Connection, *, months: int, positions: dict[str, int]) -> dict[str, int]:
    """Delete the ``retained`` rows (gaze rate) already sent of sessions that ended and started
    more than ``months`` ago; sessions and their summaries stay. Rows deleted per table."""
    out = {}
    for spec in REPLICATED:
        if spec.retained:
            out[spec.name] = conn.execute(
                f"DELETE FROM {spec.name} WHERE rowid <= ? AND session_id IN (SELECT id FROM sessions WHERE "
                "state != 'running' AND julianday(started) < julianday('now', ?))",
                (positions.get(spec.name, 0), f"-{int(months)} months")).rowcount
    if any(out.values()):
        clamp_positions(conn)
    return out
