"""The statements replication runs on the clinic store, built once per table from its columns."""

from __future__ import annotations

from functools import lru_cache

from psycopg import sql

from gazetable.service.clinic.pg import SCHEMA
from gazetable.service.clinic.pgschema import key_columns
from gazetable.service.store.replicated import BY_NAME, REPLICATED

_T = sql.Identifier
_TOMB = sql.SQL("NOT EXISTS (SELECT 1 FROM {}.tombstones x WHERE x.child_code = %s)").format(_T(SCHEMA))


@lru_cache(maxsize=64)
def upsert(table: str, cols: tuple[str, ...]) -> sql.Composed:
    """Insert one row (``table_id, local_id, child_code, *cols``; an erasable table's rows also
    take the child code again, refused when that child is erased); a row already there is
    updated, and given a new place in the clinic's order, only when it differs."""
    spec = BY_NAME[table]
    target = ("table_id", "local_id", "child_code", *cols)
    name = _T(SCHEMA, table)
    values = sql.SQL(", ").join(sql.Placeholder() * len(target))
    head = sql.SQL("INSERT INTO {} AS t ({}) ").format(name, sql.SQL(", ").join(map(_T, target)))
    body = (sql.SQL("SELECT {} WHERE ").format(values) + _TOMB) if spec.erasable else \
        sql.SQL("VALUES ({})").format(values)
    keys = key_columns(spec)
    if not spec.erasable:  # the append-only audit log: a row id is never reused
        return head + body + sql.SQL(" ON CONFLICT DO NOTHING")
    rest = [c for c in target if c not in keys]
    ours = sql.SQL(", ").join(sql.SQL("t.{}").format(_T(c)) for c in rest)
    theirs = sql.SQL(", ").join(sql.SQL("EXCLUDED.{}").format(_T(c)) for c in rest)
    return head + body + sql.SQL(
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
