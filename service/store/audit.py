"""The audit log's rows: who viewed, exported, erased or calibrated what, and when (append-only).

Rows name a child by pseudonymous code and a session by id only; ``detail`` says how (a format,
row counts), never what the data was. Writes are plain functions on the writer's connection,
so an erasure and its audit row commit in one transaction.
"""

from __future__ import annotations

import datetime as _dt
import getpass
import sqlite3
import time
from typing import Any, Literal, get_args

AuditAction = Literal["viewed_session", "viewed_report", "exported", "exported_all", "erased", "calibrated",
                      "account_changed"]
ACTIONS: tuple[str, ...] = get_args(AuditAction)
_COLUMNS = "id, at, who, action, child_code, session_id, detail"


def local_who() -> str:
    """Who a command run on the table PC acts as: ``local:<os user>``."""
    try:
        return f"local:{getpass.getuser()}"
    except (KeyError, OSError):  # no passwd entry for this uid (a container)
        return "local:?"


def insert(conn: sqlite3.Connection, *, who: str, action: str, child_code: str | None = None,
           session_id: int | None = None, detail: str = "") -> int:
    """One audit row (inside the caller's transaction); returns its id."""
    if action not in ACTIONS:
        raise ValueError(f"audit action {action!r}: use one of {', '.join(ACTIONS)}")
    if not who:
        raise ValueError("audit: who is empty (an account name or local:<user>)")
    now = time.time()
    at = _dt.datetime.fromtimestamp(now).astimezone().isoformat(timespec="seconds")
    cur = conn.execute("INSERT INTO audit (t_s, at, who, action, child_code, session_id, detail) "
                       "VALUES (?,?,?,?,?,?,?)", (now, at, who, action, child_code, session_id, detail))
    return int(cur.lastrowid)


def rows(conn: sqlite3.Connection, *, child_code: str | None = None, since_s: float | None = None,
         limit: int | None = None) -> list[dict[str, Any]]:
    """Audit rows, oldest first, optionally of one child and from ``since_s`` (Unix time) on;
    with ``limit``, the newest ``limit`` of them."""
    sql, args = f"SELECT {_COLUMNS} FROM audit WHERE 1=1", []
    if child_code is not None:
        sql += " AND child_code = ?"
        args.append(child_code)
    if since_s is not None:
        sql += " AND t_s >= ?"
        args.append(since_s)
    if limit is not None:
        sql = f"SELECT * FROM ({sql} ORDER BY id DESC LIMIT ?)"
        args.append(int(limit))
    return [dict(zip(_COLUMNS.split(", "), r)) for r in conn.execute(sql + " ORDER BY id", args).fetchall()]


def parse_since(text: str) -> float:
    """``YYYY-MM-DD`` (local midnight) or an ISO date-time (local unless it has an offset) -> Unix time.

    Raises:
        ValueError: naming the text and the forms accepted.
    """
    try:
        when = _dt.datetime.fromisoformat(text.strip())
    except ValueError:
        raise ValueError(f"since: {text!r} is not a date (YYYY-MM-DD) or ISO date-time "
                         "(YYYY-MM-DDTHH:MM[:SS][+HH:MM])") from None
    return (when if when.tzinfo else when.astimezone()).timestamp()
