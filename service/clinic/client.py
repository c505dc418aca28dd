"""The clinic store as a table's web side, its session start and the supervisor screen use it
outside replication: short connections with the ``[clinic]`` timeout, one per call."""

from __future__ import annotations

import contextlib
import datetime as _dt
import logging
import time
from collections.abc import Iterator
from typing import Any

import psycopg

from gazetable.service.clinic import pg, queries
from gazetable.service.clinic.settings import ClinicConfig

logger = logging.getLogger(__name__)


class Clinic:
    """The clinic store of ``cfg``, seen from ``where`` (a table id, or ``supervisor:<host>``)."""

    def __init__(self, cfg: ClinicConfig, *, where: str) -> None:
        self.cfg = cfg
        self.where = where

    @contextlib.contextmanager
    def connection(self) -> Iterator[psycopg.Connection]:
        """An autocommit connection; :class:`~.pg.ClinicStoreError` when unreachable or refused."""
        conn = pg.connect(self.cfg, autocommit=True)
        try:
            yield conn
        except psycopg.Error as exc:
            raise pg.ClinicStoreError(f"clinic store {pg.where(self.cfg)}: {pg.first_line(exc)}") from None
        finally:
            conn.close()

    def first_table_of(self, code: str) -> str | None:
        """The table a child code was first seen at (None: the clinic has no such child)."""
        with self.connection() as c:
            row = c.execute(f"SELECT first_table FROM {pg.SCHEMA}.children WHERE code = %s", (code,)).fetchone()
        return None if row is None else str(row[0])

    def erased_on(self, code: str) -> str | None:
        with self.connection() as c:
            row = c.execute(f"SELECT erased_at FROM {pg.SCHEMA}.tombstones WHERE child_code = %s", (code,)).fetchone()
        return None if row is None else row[0].isoformat(timespec="seconds")

    def child_params(self, code: str, keys: list[str]) -> list[tuple[str, str, str, int]]:
        """(table_id, key, value_json, server_seq) of a child's parameters at every table."""
        with self.connection() as c:
            return [tuple(r) for r in c.execute(
                f"SELECT table_id, key, value_json, server_seq FROM {pg.SCHEMA}.child_params WHERE child_code = %s "
                "AND key = ANY(%s) ORDER BY server_seq", (code, keys)).fetchall()]

    # -- the clinic's pages --------------------------------------------------------------------
    def children(self) -> list[dict[str, Any]]:
        with self.connection() as c:
            return queries.children(c)

    def child_sessions(self, code: str) -> list[dict[str, Any]]:
        with self.connection() as c:
            return queries.child_sessions(c, code)

    def session_detail(self, table_id: str, session_id: int) -> dict[str, Any] | None:
        with self.connection() as c:
            return queries.session_detail(c, table_id, session_id)

    def status(self) -> list[dict[str, Any]]:
        with self.connection() as c:
            return queries.status(c)

    def audit(self, *, who: str, action: str, child_code: str | None = None, session_id: int | None = None,
              detail: str = "") -> None:
        """An access to children's data through the clinic's pages, into the clinic's audit log
        (``table_id`` says where it was viewed from; its own sequence number is its local id)."""
        now = time.time()
        at = _dt.datetime.fromtimestamp(now).astimezone().isoformat(timespec="seconds")
        with self.connection() as c:
            c.execute(f"INSERT INTO {pg.SCHEMA}.audit (table_id, local_id, child_code, t_s, at, who, action, "
                      f"session_id, detail) VALUES (%s, nextval('{pg.SCHEMA}.clinic_order'), %s, %s, %s, %s, %s, %s, "
                      "%s)", (f"clinic:{self.where}", child_code, now, at, who, action, session_id, detail))
