"""Accounts: local users with argon2id password hashes and a role, in their own small SQLite file.

Accounts live apart from the clinical store (``users.db`` next to it) so erasing a child never
touches them and the store's schema stays about children and sessions. Passwords are hashed
with argon2id (memory-hard, argon2-cffi's defaults: 64 MiB, 3 passes), never stored. A role is
``therapist`` (sessions, markers, reports, one session's export) or ``admin`` (also erasing a
child, managing accounts, exporting everything, the audit log). A ``users.db`` from before roles
is upgraded on open: its first account (the oldest) becomes the admin, and the log says so.
"""

from __future__ import annotations

import functools
import hashlib
import logging
import re
import secrets
import sqlite3
import threading
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Literal, get_args

from argon2 import PasswordHasher
from argon2.exceptions import InvalidHashError, VerificationError, VerifyMismatchError

logger = logging.getLogger(__name__)

Role = Literal["therapist", "admin"]
ROLES: tuple[str, ...] = get_args(Role)
USERNAME_RE = re.compile(r"^[A-Za-z0-9_.-]{2,64}$")
MIN_PASSWORD_LEN = 12
_SCHEMA = """
CREATE TABLE IF NOT EXISTS users (
    name TEXT PRIMARY KEY,
    pw_hash TEXT NOT NULL,
    created_s REAL NOT NULL,
    one_time INTEGER NOT NULL DEFAULT 0,
    role TEXT NOT NULL DEFAULT 'therapist' CHECK (role IN ('therapist', 'admin'))
)
"""
_ADD_ROLE = ("ALTER TABLE users ADD COLUMN role TEXT NOT NULL DEFAULT 'therapist' "
             "CHECK (role IN ('therapist', 'admin'))")


class UserError(ValueError):
    """A bad user name or password, or a name that exists / does not exist."""


@dataclass(frozen=True, slots=True)
class User:
    name: str
    created_s: float
    one_time: bool
    role: Role = "therapist"


def check_password(name: str, password: str) -> None:
    """At least :data:`MIN_PASSWORD_LEN` characters and not the user name (in any case)."""
    if len(password) < MIN_PASSWORD_LEN:
        raise UserError(f"user {name!r}: password must have at least {MIN_PASSWORD_LEN} characters")
    if password.strip().casefold() == name.casefold():
        raise UserError(f"user {name!r}: the password must not be the user name")


def _check_role(role: str) -> None:
    if role not in ROLES:
        raise UserError(f"role {role!r}: use one of {', '.join(ROLES)}")


class UserDB:
    """Local therapist accounts. Thread-safe (one connection, one lock: logins are rare)."""

    def __init__(self, path: str | Path, *, hasher: PasswordHasher | None = None) -> None:
        self.path = Path(path)
        try:
            self.path.parent.mkdir(parents=True, exist_ok=True)
            self._db = sqlite3.connect(str(self.path), check_same_thread=False)
            self._db.execute(_SCHEMA)
            self._add_roles()
            self._db.commit()
        except (OSError, sqlite3.Error) as exc:
            raise UserError(f"{self.path}: cannot open the accounts database: {exc}") from None
        self._lock = threading.Lock()
        self._ph = hasher or PasswordHasher()

    def _add_roles(self) -> None:
        """Upgrade a database from before roles: everyone a therapist, the oldest account the admin."""
        columns = {r[1] for r in self._db.execute("PRAGMA table_info(users)")}
        if "role" in columns:
            return
        self._db.execute(_ADD_ROLE)
        first = self._db.execute("SELECT name FROM users ORDER BY created_s, name LIMIT 1").fetchone()
        if first is not None:
            self._db.execute("UPDATE users SET role='admin' WHERE name=?", (first[0],))
            logger.warning("%s: accounts now have roles; %r, the first account, is the admin and every other "
                           "account a therapist (change with `gazetable user role NAME admin`)", self.path, first[0])

    def close(self) -> None:
        with self._lock:
            self._db.close()

    def count(self) -> int:
        with self._lock:
            return int(self._db.execute("SELECT COUNT(*) FROM users").fetchone()[0])

    def list(self) -> list[User]:
        with self._lock:
            rows = self._db.execute("SELECT name, created_s, one_time, role FROM users ORDER BY name").fetchall()
        return [User(r[0], float(r[1]), bool(r[2]), r[3]) for r in rows]

    def add(self, name: str, password: str, *, role: Role = "therapist", one_time: bool = False) -> User:
        """Create an account; the name must be new, the password pass :func:`check_password`."""
        if not USERNAME_RE.match(name):
            raise UserError(f"user name {name!r}: use 2-64 letters, digits, '_', '.' or '-'")
        check_password(name, password)
        _check_role(role)
        pw_hash = self._ph.hash(password)
        now = time.time()
        with self._lock:
            try:
                self._db.execute("INSERT INTO users (name, pw_hash, created_s, one_time, role) VALUES (?, ?, ?, ?, ?)",
                                 (name, pw_hash, now, int(one_time), role))
                self._db.commit()
            except sqlite3.IntegrityError:
                raise UserError(f"user {name!r} already exists in {self.path}") from None
        logger.info("account %s (%s) created in %s", name, role, self.path)
        return User(name, now, one_time, role)

    def login_key(self, name: str) -> str | None:
        """Changes whenever the account's password does (a fresh salt each time); ``None`` when
        there is no such account. Logins remember it, so they end with the password."""
        with self._lock:
            row = self._db.execute("SELECT pw_hash FROM users WHERE name = ?", (name,)).fetchone()
        return None if row is None else hashlib.sha256(row[0].encode()).hexdigest()[:16]

    def role(self, name: str) -> str | None:
        """The account's role, ``None`` when there is no such account."""
        with self._lock:
            row = self._db.execute("SELECT role FROM users WHERE name = ?", (name,)).fetchone()
        return None if row is None else str(row[0])

    def _admins_besides(self, name: str) -> int:
        return int(self._db.execute("SELECT COUNT(*) FROM users WHERE role='admin' AND name != ?",
                                    (name,)).fetchone()[0])

    def set_role(self, name: str, role: str) -> None:
        """Change a role; the last admin cannot become a therapist."""
        _check_role(role)
        with self._lock:
            if self._db.execute("SELECT 1 FROM users WHERE name = ?", (name,)).fetchone() is None:
                raise UserError(f"no user {name!r} in {self.path}")
            if role != "admin" and self._admins_besides(name) == 0:
                raise UserError(f"user {name!r} is the only admin: make another account admin first")
            self._db.execute("UPDATE users SET role = ? WHERE name = ?", (role, name))
            self._db.commit()
        logger.info("account %s is now %s", name, role)

    def remove(self, name: str) -> None:
        """Delete an account; the last admin stays."""
        with self._lock:
            row = self._db.execute("SELECT role FROM users WHERE name = ?", (name,)).fetchone()
            if row is None:
                raise UserError(f"no user {name!r} in {self.path}")
            if row[0] == "admin" and self._admins_besides(name) == 0:
                raise UserError(f"user {name!r} is the only admin: make another account admin first")
            self._db.execute("DELETE FROM users WHERE name = ?", (name,))
            self._db.commit()
        logger.info("account %s removed from %s", name, self.path)

    def is_one_time(self, name: str) -> bool:
        with self._lock:
            row = self._db.execute("SELECT one_time FROM users WHERE name = ?", (name,)).fetchone()
        return bool(row and row[0])

    def set_password(self, name: str, password: str, *, one_time: bool = False) -> None:
        """A new password (``one_time``: an admin's reset, to be changed at the next login)."""
        check_password(name, password)
        pw_hash = self._ph.hash(password)
        with self._lock:
            cur = self._db.execute("UPDATE users SET pw_hash = ?, one_time = ? WHERE name = ?",
                                   (pw_hash, int(one_time), name))
            self._db.commit()
        if cur.rowcount == 0:
            raise UserError(f"no user {name!r} in {self.path}")

    def verify(self, name: str, password: str) -> bool:
        """True when ``password`` is right for ``name``. Unknown names cost a hash too (no timing oracle)."""
        with self._lock:
            row = self._db.execute("SELECT pw_hash FROM users WHERE name = ?", (name,)).fetchone()
        if row is None:
            try:
                self._ph.verify(_dummy_hash(), password)
            except VerificationError:
                pass
            return False
        try:
            self._ph.verify(row[0], password)
        except VerifyMismatchError:
            return False
        except (VerificationError, InvalidHashError):
            logger.warning("account %s has an unreadable password hash in %s", name, self.path)
            return False
        if self._ph.check_needs_rehash(row[0]):
            with self._lock:
                self._db.execute("UPDATE users SET pw_hash = ? WHERE name = ?", (self._ph.hash(password), name))
                self._db.commit()
        return True


@functools.lru_cache(maxsize=1)
def _dummy_hash() -> str:
    """A hash to verify against for unknown names; made once, when first needed (it costs ~0.1 s)."""
    return PasswordHasher().hash(secrets.token_urlsafe(16))


def new_password() -> str:
    """A random one-time password (about 96 bits, URL-safe)."""
    return secrets.token_urlsafe(12)


def ensure_first_account(db: UserDB, *, name: str = "therapist") -> str | None:
    """On a first run with no accounts, create ``name`` (an admin) with a one-time password and return it."""
    if db.count() > 0:
        return None
    password = new_password()
    db.add(name, password, role="admin", one_time=True)
    return password
