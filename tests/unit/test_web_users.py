"""Therapist accounts and login sessions (argon2id hashes in a real SQLite file)."""

from __future__ import annotations

import sqlite3

import pytest
from argon2 import PasswordHasher

from gazetable.web.auth import SessionManager
from gazetable.web.users import UserDB, UserError, ensure_first_account

# Cheap parameters keep the tests fast; the product uses argon2-cffi's defaults (64 MiB).
FAST = PasswordHasher(time_cost=1, memory_cost=8192, parallelism=1)


def test_password_is_stored_as_argon2id_hash_only(tmp_path):
    db = UserDB(tmp_path / "users.db", hasher=FAST)
    db.add("ana", "correct horse battery")
    db.close()
    row = sqlite3.connect(tmp_path / "users.db").execute("SELECT pw_hash FROM users WHERE name='ana'").fetchone()
    assert row[0].startswith("$argon2id$") and "correct horse" not in row[0]


def test_verify_right_wrong_and_unknown(tmp_path):
    db = UserDB(tmp_path / "users.db", hasher=FAST)
    db.add("ana", "correct horse battery")
    assert db.verify("ana", "correct horse battery")
    assert not db.verify("ana", "correct horse batterY")
    assert not db.verify("bob", "correct horse battery")


def test_default_hasher_is_memory_hard(tmp_path):
    ph = UserDB(tmp_path / "users.db")._ph
    assert ph.memory_cost >= 64 * 1024 and ph.type.name == "ID"


@pytest.mark.parametrize("name,password,msg", [
    ("a", "long enough pw", "user name"),
    ("ana smith", "long enough pw", "user name"),
    ("ana", "short", "at least 10"),
])
def test_bad_accounts_refused_with_message(tmp_path, name, password, msg):
    db = UserDB(tmp_path / "users.db", hasher=FAST)
    with pytest.raises(UserError, match=msg):
        db.add(name, password)


def test_duplicate_and_password_change(tmp_path):
    db = UserDB(tmp_path / "users.db", hasher=FAST)
    db.add("ana", "first password!", one_time=True)
    with pytest.raises(UserError, match="already exists"):
        db.add("ana", "another password")
    assert db.is_one_time("ana")
    db.set_password("ana", "second password")
    assert not db.is_one_time("ana")
    assert db.verify("ana", "second password") and not db.verify("ana", "first password!")
    with pytest.raises(UserError, match="no user"):
        db.set_password("bob", "whatever password")


def test_first_account_only_once(tmp_path):
    db = UserDB(tmp_path / "users.db", hasher=FAST)
    pw = ensure_first_account(db)
    assert pw is not None and len(pw) >= 12 and db.verify("therapist", pw) and db.is_one_time("therapist")
    assert ensure_first_account(db) is None
    assert [u.name for u in db.list()] == ["therapist"]


def test_unreadable_db_named(tmp_path):
    bad = tmp_path / "users.db"
    bad.write_bytes(b"this is not sqlite" * 100)
    with pytest.raises(UserError, match="users.db"):
        UserDB(bad, hasher=FAST)


def test_sessions_expire_and_lock_out():
    sm = SessionManager(idle_timeout_s=-1.0)
    token, csrf = sm.create("ana")
    assert token != csrf and sm.get(token) is None  # already idle too long
    sm = SessionManager(max_failures=3, lockout_s=60.0)
    for _ in range(3):
        assert not sm.locked_out("ana")
        sm.record_failure("ana")
    assert sm.locked_out("ana") and not sm.locked_out("bob")
    token, _ = sm.create("ana")  # a successful login clears the failures
    assert not sm.locked_out("ana") and sm.get(token).user == "ana"
    sm.drop(token)
    assert sm.get(token) is None


@pytest.mark.parametrize("target,expected", [
    ("/dashboard/", "/dashboard/"), ("/sessions/3/report", "/sessions/3/report"),
    ("https://evil.example/", "/dashboard/"), ("//evil.example/x", "/dashboard/"),
    ("/\\evil.example", "/dashboard/"), ("dashboard", "/dashboard/"),
])
def test_login_redirect_stays_on_site(target, expected):
    from gazetable.web.app import _safe_next

    assert _safe_next(target) == expected
