"""Connections to the clinic store (PostgreSQL through psycopg 3) and their errors in words."""

from __future__ import annotations

import logging
from typing import Any

import psycopg
from psycopg.conninfo import conninfo_to_dict

from gazetable.service.clinic.settings import ClinicConfig

logger = logging.getLogger(__name__)

SCHEMA = "gazetable"


class ClinicStoreError(RuntimeError):
    """The clinic store cannot be used; the message says where and why."""


def where(cfg: ClinicConfig) -> str:
    """``host[:port]/dbname`` of the DSN, for messages (never the password)."""
    d = conninfo_to_dict(cfg.dsn)
    host = d.get("host") or "localhost"
    port = f":{d['port']}" if d.get("port") else ""
    return f"{host}{port}/{d.get('dbname') or d.get('user') or '?'}"


def connect(cfg: ClinicConfig, *, autocommit: bool = False, timeout_s: float | None = None) -> psycopg.Connection:
    """A connection to the clinic store.

    Raises:
        ClinicStoreError: unreachable, refused or the password file unreadable (with the reason).
    """
    kw: dict[str, Any] = {"connect_timeout": max(1, round(timeout_s or cfg.connect_timeout_s)),
                          "application_name": "gazetable", "autocommit": autocommit}
    try:
        password = cfg.password()
    except OSError as exc:
        raise ClinicStoreError(str(exc)) from None
    if password is not None:
        kw["password"] = password
    try:
        return psycopg.connect(cfg.dsn, **kw)
    except psycopg.Error as exc:
        raise ClinicStoreError(f"clinic store {where(cfg)}: {first_line(exc)}") from None


def first_line(exc: BaseException) -> str:
    """The first line of a driver error (libpq's messages run over several)."""
    text = str(exc).strip()
    return text.splitlines()[0] if text else type(exc).__name__


def is_connection_error(exc: BaseException) -> bool:
    """Errors that a later retry may cure (the server down or restarting), as opposed to a refusal."""
    return isinstance(exc, (psycopg.OperationalError, psycopg.InterfaceError)) and not isinstance(
        exc, psycopg.errors.InsufficientPrivilege)
