"""Reads for the web and report layers, and child erasure (plain functions on a connection)."""

from __future__ import annotations

import json
import logging
import sqlite3
from typing import Any

import numpy as np

from gazetable.core.types import AttentionEstimate, Cue, Episode, GazeRay, Marker, TableObject

logger = logging.getLogger(__name__)

_PER_SESSION = ("gaze_samples", "attention", "episodes", "markers", "cues", "objects", "labels", "corrections",
                "notes", "summaries")


def _dicts(rows: list[sqlite3.Row]) -> list[dict[str, Any]]:
    return [dict(r) for r in rows]


def child_param(conn: sqlite3.Connection, code: str, key: str) -> str | None:
    row = conn.execute("SELECT p.value_json FROM child_params p JOIN children c ON c.id=p.child_id "
                       "WHERE c.code=? AND p.key=?", (code, key)).fetchone()
    return None if row is None else str(row[0])


def list_children(conn: sqlite3.Connection) -> list[dict[str, Any]]:
    return _dicts(conn.execute(
        "SELECT c.code, c.created, c.note, count(s.id) AS sessions FROM children c "
        "LEFT JOIN sessions s ON s.child_id=c.id GROUP BY c.id ORDER BY c.code").fetchall())


_SESSION_COLS = ("s.id, c.code AS child_code, s.table_id, s.started, s.ended, s.start_ns, s.end_ns, s.state, "
                 "s.stop_reason")


def list_sessions(conn: sqlite3.Connection, *, child_code: str | None = None) -> list[dict[str, Any]]:
    sql = f"SELECT {_SESSION_COLS} FROM sessions s LEFT JOIN children c ON c.id=s.child_id"
    args: tuple[Any, ...] = ()
    if child_code is not None:
        sql += " WHERE c.code=?"
        args = (child_code,)
    return _dicts(conn.execute(sql + " ORDER BY s.id", args).fetchall())


def session_detail(conn: sqlite3.Connection, session_id: int) -> dict[str, Any] | None:
    row = conn.execute(f"SELECT {_SESSION_COLS}, s.config_json, s.rig_json FROM sessions s "
                       "LEFT JOIN children c ON c.id=s.child_id WHERE s.id=?", (session_id,)).fetchone()
    if row is None:
        return None
    d = dict(row)
    d["config"] = json.loads(d.pop("config_json"))
    d["rig"] = json.loads(d.pop("rig_json"))
    d["counts"] = {t: count(conn, t, session_id) for t in _PER_SESSION}
    return d


def count(conn: sqlite3.Connection, table: str, session_id: int) -> int:
    if table not in _PER_SESSION:
        raise ValueError(f"no per-session table {table!r} (have {list(_PER_SESSION)})")
    return int(conn.execute(f"SELECT count(*) FROM {table} WHERE session_id=?", (session_id,)).fetchone()[0])


def _vec(a: Any, b: Any, c: Any) -> tuple[float, float, float] | None:
    return None if a is None else (float(a), float(b), float(c))


def gaze_samples(conn: sqlite3.Connection, session_id: int) -> list[GazeRay]:
    rows = conn.execute("SELECT * FROM gaze_samples WHERE session_id=? ORDER BY t_ns", (session_id,)).fetchall()
    return [GazeRay(t_ns=r["t_ns"], origin_mm=_vec(r["ox"], r["oy"], r["oz"]) or (np.nan,) * 3,
                    direction=_vec(r["dx"], r["dy"], r["dz"]) or (np.nan,) * 3, confidence=r["confidence"],
                    sensor_id=r["sensor_id"], source=r["source"], left_direction=_vec(r["lx"], r["ly"], r["lz"]),
                    right_direction=_vec(r["rx"], r["ry"], r["rz"]), head_direction=_vec(r["hx"], r["hy"], r["hz"]),
                    head_yaw_deg=r["head_yaw_deg"], reason=r["reason"]) for r in rows]


def gaze_arrays(conn: sqlite3.Connection, session_id: int) -> dict[str, np.ndarray]:
    """Columns as arrays for plots and reports: t_ns (N,), origin_mm (N,3), direction (N,3), ..."""
    rows = conn.execute("SELECT t_ns, ox, oy, oz, dx, dy, dz, confidence, sensor_id FROM gaze_samples "
                        "WHERE session_id=? ORDER BY t_ns", (session_id,)).fetchall()
    num = np.array([tuple(r)[:8] for r in rows], dtype=float).reshape(-1, 8)
    return {"t_ns": num[:, 0].astype(np.int64), "origin_mm": num[:, 1:4], "direction": num[:, 4:7],
            "confidence": num[:, 7], "sensor_id": np.array([r["sensor_id"] for r in rows], dtype=object)}


def attention(conn: sqlite3.Connection, session_id: int) -> list[AttentionEstimate]:
    rows = conn.execute("SELECT * FROM attention WHERE session_id=? ORDER BY t_ns", (session_id,)).fetchall()
    return [AttentionEstimate(t_ns=r["t_ns"], posterior=json.loads(r["posterior_json"]), map_target=r["map_target"],
                              map_probability=r["map_probability"], sensor_id=r["sensor_id"],
                              gaze_confidence=r["gaze_confidence"]) for r in rows]


def episodes(conn: sqlite3.Connection, session_id: int) -> list[Episode]:
    rows = conn.execute("SELECT * FROM episodes WHERE session_id=? ORDER BY start_ns, id", (session_id,)).fetchall()
    return [Episode(kind=r["kind"], target=r["target"], start_ns=r["start_ns"], end_ns=r["end_ns"],
                    duration_s=r["duration_s"], mean_posterior=r["mean_posterior"], cue_id=r["cue_id"],
                    latency_s=r["latency_s"], success=None if r["success"] is None else bool(r["success"]),
                    caption=r["caption"]) for r in rows]


def markers(conn: sqlite3.Connection, session_id: int) -> list[Marker]:
    rows = conn.execute("SELECT * FROM markers WHERE session_id=? ORDER BY t_ns, id", (session_id,)).fetchall()
    return [Marker(t_ns=r["t_ns"], kind=r["kind"], source=r["source"], note=r["note"], target_id=r["target_id"])
            for r in rows]


def cues(conn: sqlite3.Connection, session_id: int) -> list[Cue]:
    rows = conn.execute("SELECT * FROM cues WHERE session_id=? ORDER BY t_ns, id", (session_id,)).fetchall()
    return [Cue(t_ns=r["t_ns"], who=r["who"], target_id=r["target_id"], cue_id=r["cue_id"]) for r in rows]


def objects(conn: sqlite3.Connection, session_id: int) -> list[TableObject]:
    """The objects of a session with the latest therapist label applied."""
    rows = conn.execute("SELECT o.data_json, (SELECT l.label FROM labels l WHERE l.session_id=o.session_id AND "
                        "l.object_id=o.object_id ORDER BY l.id DESC LIMIT 1) AS relabel FROM objects o "
                        "WHERE o.session_id=? ORDER BY o.object_id", (session_id,)).fetchall()
    out = []
    for r in rows:
        d = json.loads(r["data_json"])
        if r["relabel"]:
            d["label"] = r["relabel"]
        out.append(TableObject.from_dict(d))
    return out


def attention_at(conn: sqlite3.Connection, session_id: int, t_ns: int) -> str | None:
    """The MAP target decided at ``t_ns`` (the last decision at or before it; else the first after)."""
    row = conn.execute("SELECT map_target FROM attention WHERE session_id=? AND t_ns<=? ORDER BY t_ns DESC LIMIT 1",
                       (session_id, t_ns)).fetchone()
    if row is None:
        row = conn.execute("SELECT map_target FROM attention WHERE session_id=? ORDER BY t_ns LIMIT 1",
                           (session_id,)).fetchone()
    return None if row is None else str(row[0])


def time_range(conn: sqlite3.Connection, session_id: int) -> tuple[int, int] | None:
    """First and last stored time (ns) of the session's gaze and attention rows."""
    lo, hi = None, None
    for table in ("gaze_samples", "attention"):
        a, b = conn.execute(f"SELECT min(t_ns), max(t_ns) FROM {table} WHERE session_id=? AND t_ns > 0",
                            (session_id,)).fetchone()
        if a is not None:
            lo, hi = (a, b) if lo is None else (min(lo, a), max(hi, b))
    return None if lo is None else (int(lo), int(hi))


def corrections(conn: sqlite3.Connection, session_id: int) -> list[dict[str, Any]]:
    """A session's corrections in the order they were made."""
    out = _dicts(conn.execute("SELECT id, session_id, t_ns, created, user, kind, system_target, target, live, note "
                              "FROM corrections WHERE session_id=? ORDER BY id", (session_id,)).fetchall())
    for d in out:
        d["live"] = bool(d["live"])
    return out


def notes(conn: sqlite3.Connection, session_id: int) -> list[dict[str, Any]]:
    return _dicts(conn.execute("SELECT id, created, user, text FROM notes WHERE session_id=? ORDER BY id",
                               (session_id,)).fetchall())


def summary(conn: sqlite3.Connection, session_id: int) -> dict[str, Any] | None:
    """The summary written when the session stopped: created, html, pdf (bytes), indices (dict)."""
    row = conn.execute("SELECT created, html, pdf, indices_json FROM summaries WHERE session_id=?",
                       (session_id,)).fetchone()
    if row is None:
        return None
    return {"created": row["created"], "html": row["html"], "pdf": bytes(row["pdf"]),
            "indices": json.loads(row["indices_json"])}


def summary_indices(conn: sqlite3.Connection) -> dict[int, dict[str, Any]]:
    """The stored attention indices of every summarised session, by session id."""
    return {int(r[0]): json.loads(r[1]) for r in conn.execute("SELECT session_id, indices_json FROM summaries")}


def calibrations(conn: sqlite3.Connection) -> list[dict[str, Any]]:
    rows = conn.execute("SELECT id, created, rig_json, rms_json, note FROM calibrations ORDER BY id").fetchall()
    return [{"id": r["id"], "created": r["created"], "rig": json.loads(r["rig_json"]),
             "rms_px": json.loads(r["rms_json"]), "note": r["note"]} for r in rows]


def erase_child(conn: sqlite3.Connection, code: str) -> dict[str, int]:
    """Delete a child's rows in every table (inside the caller's transaction)."""
    row = conn.execute("SELECT id FROM children WHERE code=?", (code,)).fetchone()
    if row is None:
        raise KeyError(f"no child with code {code!r}")
    child_id = int(row[0])
    sessions = "(SELECT id FROM sessions WHERE child_id=?)"
    removed: dict[str, int] = {}
    # Explicit deletes (not only ON DELETE CASCADE) so the counts can be reported and a database
    # opened without foreign_keys still loses everything.
    for table in _PER_SESSION:
        removed[table] = conn.execute(f"DELETE FROM {table} WHERE session_id IN {sessions}", (child_id,)).rowcount
    removed["sessions"] = conn.execute("DELETE FROM sessions WHERE child_id=?", (child_id,)).rowcount
    removed["child_params"] = conn.execute("DELETE FROM child_params WHERE child_id=?", (child_id,)).rowcount
    removed["children"] = conn.execute("DELETE FROM children WHERE id=?", (child_id,)).rowcount
    logger.info("erased child %s: %s", code, removed)
    return removed
