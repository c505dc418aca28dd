"""Therapist accounts: local users with argon2id password hashes in their own small SQLite file.

Accounts live apart from the clinical store (``users.db`` next to it) so erasing a child never
touches them and the store's schema stays about children and sessions. Passwords are hashed
with argon2id (memory-hard, argon2-cffi's defaults: 64 MiB, 3 passes), never stored.
"""

from __future__ import annotations

import functools
import logging
import re
import secrets
import sqlite3
import threading
import time
from dataclasses import dataclass
from pathlib import Path

from argon2 import PasswordHasher
from argon2.exceptions import InvalidHashError, VerificationError, VerifyMismatchError

logger = logging.getLogger(__name__)

USERNAME_RE = re.compile(r"^[A-Za-z0-9_.-]{2,64}$")
MIN_PASSWORD_LEN = 10
_SCHEMA = """
CREATE TABLE IF NOT EXISTS users (
    name TEXT PRIMARY KEY,
    pw_hash TEXT NOT NULL,
    created_s REAL NOT NULL,
    one_time INTEGER NOT NULL DEFAULT 0
)
"""


class UserError(ValueError):
    """A bad user name or password, or a name that exists / does not exist."""


@dataclass(frozen=True, slots=True)
class User:
    name: str
    created_s: float
    one_time: bool


class UserDB:
    """Local therapist accounts. Thread-safe (one connection, one lock: logins are rare)."""

    def __init__(self, path: str | Path, *, hasher: PasswordHasher | None = None) -> None:
        self.path = Path(path)
        try:
            self.path.parent.mkdir(parents=True, exist_ok=True)
            self._db = sqlite3.connect(str(self.path), check_same_thread=False)
            self._db.execute(_SCHEMA)
            self._db.commit()
        except (OSError, sqlite3.Error) as exc:
            raise UserError(f"{self.path}: cannot open the accounts database: {exc}") from None
        self._lock = threading.Lock()
        self._ph = hasher or PasswordHasher()

    def close(self) -> None:
        with self._lock:
            self._db.close()

    def count(self) -> int:
        with self._lock:
            return int(self._db.execute("SELECT COUNT(*) FROM users").fetchone()[0])

    def list(self) -> list[User]:
        with self._lock:
            rows = self._db.execute("SELECT name, created_s, one_time FROM users ORDER BY name").fetchall()
        return [User(r[0], float(r[1]), bool(r[2])) for r in rows]

    def add(self, name: str, password: str, *, one_time: bool = False) -> User:
        """Create an account; the name must be new, the password at least 10 characters."""
        if not USERNAME_RE.match(name):
            raise UserError(f"user name {name!r}: use 2-64 letters, digits, '_', '.' or '-'")
        if len(password) < MIN_PASSWORD_LEN:
            raise UserError(f"user {name!r}: password must have at least {MIN_PASSWORD_LEN} characters")
        pw_hash = self._ph.hash(password)
        now = time.time()
        with self._lock:
            try:
                self._db.execute("INSERT INTO users (name, pw_hash, created_s, one_time) VALUES (?, ?, ?, ?)",
                                 (name, pw_hash, now, int(one_time)))
                self._db.commit()
            except sqlite3.IntegrityError:
                raise UserError(f"user {name!r} already exists in {self.path}") from None
        logger.info("account %s created in %s", name, self.path)
        return User(name, now, one_time)

    def is_one_time(self, name: str) -> bool:
        with self._lock:
            row = self._db.execute("SELECT one_time FROM users WHERE name = ?", (name,)).fetchone()
        return bool(row and row[0])

    def set_password(self, name: str, password: str) -> None:
        if len(password) < MIN_PASSWORD_LEN:
            raise UserError(f"user {name!r}: password must have at least {MIN_PASSWORD_LEN} characters")
        pw_hash = self._ph.hash(password)
        with self._lock:
            cur = self._db.execute("UPDATE users SET pw_hash = ?, one_time = 0 WHERE name = ?", (pw_hash, name))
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
    """On a first run with no accounts, create ``name`` with a one-time password and return it."""
    if db.count() > 0:
        return None
    password = new_password()
    db.add(name, password, one_time=True)
    return password
