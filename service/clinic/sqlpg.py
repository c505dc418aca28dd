"""The statements replication runs on the clinic store, built once per table from its columns."""

from __future__ import annotations

from functools import lru_cache

from psycopg import sql

from gazetable.service.clinic.pg import SCHEMA
from gazetable.service.clinic.pgschema import key_columns
from gazetable.service.store.replicated import BY_NAME, REPLICATED

_T = sql.Identifier
_TOMB = sql.SQL("NOT EXISTS (SELECT 1 FROM {}.tombstones x WHERE x.child_code = %s)").format(_T(SCHEMA))


def staging(table: str) -> sql.Identifier:
    """The session's temporary table a batch's rows of ``table`` are copied into."""
    return _T(f"repl_in_{table}")


@lru_cache(maxsize=64)
def create_staging(table: str, cols: tuple[str, ...]) -> sql.Composed:
    """A temporary table of the clinic table's columns (``table_id, local_id, child_code,
    *cols``), emptied at every commit, made once per connection."""
    target = ("table_id", "local_id", "child_code", *cols)
    return sql.SQL("CREATE TEMP TABLE IF NOT EXISTS {} ON COMMIT DELETE ROWS AS SELECT {} FROM {} WITH NO DATA").format(
        staging(table), sql.SQL(", ").join(map(_T, target)), _T(SCHEMA, table))


@lru_cache(maxsize=64)
def copy_in(table: str, cols: tuple[str, ...]) -> sql.Composed:
    """``COPY`` of a batch's rows (``table_id, local_id, child_code, *cols``) into the staging table."""
    target = ("table_id", "local_id", "child_code", *cols)
    return sql.SQL("COPY {} ({}) FROM STDIN").format(staging(table), sql.SQL(", ").join(map(_T, target)))


@lru_cache(maxsize=64)
def upsert(table: str, cols: tuple[str, ...]) -> sql.Composed:
    """The staged rows into the clinic table, in local id order (the clinic's order follows it);
    an erasable table's rows of an erased child are refused. A row already there is updated,
    and given a new place in the clinic's order, only when it differs."""
    spec = BY_NAME[table]
    target = ("table_id", "local_id", "child_code", *cols)
    name = _T(SCHEMA, table)
    listed = sql.SQL(", ").join(map(_T, target))
    head = sql.SQL("INSERT INTO {} AS t ({}) SELECT {} FROM {} s ").format(name, listed, listed, staging(table))
    if spec.erasable:
        head += sql.SQL("WHERE NOT EXISTS (SELECT 1 FROM {}.tombstones x WHERE x.child_code = s.child_code) ").format(
            _T(SCHEMA))
    head += sql.SQL("ORDER BY s.local_id")
    keys = key_columns(spec)
    if not spec.erasable:  # the append-only audit log: a row id is never reused
        return head + sql.SQL(" ON CONFLICT DO NOTHING")
    rest = [c for c in target if c not in keys]
    ours = sql.SQL(", ").join(sql.SQL("t.{}").format(_T(c)) for c in rest)
    theirs = sql.SQL(", ").join(sql.SQL("EXCLUDED.{}").format(_T(c)) for c in rest)
    return head + sql.SQL(
        " ON CONFLICT ({}) DO UPDATE SET ({}, server_seq) = ({}, nextval({})) WHERE ({}) IS DISTINCT FROM ({})").format(
        sql.SQL(", ").join(map(_T, keys)), sql.SQL(", ").join(map(_T, rest)), theirs,
        sql.Literal(f"{SCHEMA}.clinic_order"), ours, theirs)


def register_child() -> sql.Composed:
    """A child code seen for the first time, with the table it came from (never an erased one)."""
    return sql.SQL("INSERT INTO {}.children (code, first_table) SELECT %s, %s WHERE ").format(_T(SCHEMA)) + _TOMB + \
        sql.SQL(" ON CONFLICT (code) DO NOTHING")


def erase_statements() -> list[sql.Composed]:
    """Deletes of one child (parameter: the code) in every erasable table and the registry."""
    out = [sql.SQL("DELETE FROM {} WHERE child_code = %s").format(_T(SCHEMA, r.name)) for r in REPLICATED
           if r.erasable]
    return out + [sql.SQL("DELETE FROM {}.children WHERE code = %s").format(_T(SCHEMA))]
