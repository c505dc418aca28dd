"""Accounts, roles, login sessions and failed-login limits (argon2id hashes in a real SQLite file)."""

from __future__ import annotations

import logging
import sqlite3
import time

import pytest
from argon2 import PasswordHasher

from gazetable.web.auth import SessionManager
from gazetable.web.limits import LoginLimits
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
    ("ana", "short", "at least 12"),
    ("ana", "eleven char", "at least 12"),
    ("ana.maria.lopez", "Ana.Maria.Lopez", "must not be the user name"),
    ("ana", "long enough pw", None),
])
def test_bad_accounts_refused_with_message(tmp_path, name, password, msg):
    db = UserDB(tmp_path / "users.db", hasher=FAST)
    if msg is None:
        assert db.add(name, password).role == "therapist"
        return
    with pytest.raises(UserError, match=msg):
        db.add(name, password)
    with pytest.raises(UserError, match="role 'boss'"):
        db.add("carla", "long enough pw", role="boss")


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
    assert [(u.name, u.role) for u in db.list()] == [("therapist", "admin")]


def test_last_admin_stays(tmp_path):
    db = UserDB(tmp_path / "users.db", hasher=FAST)
    db.add("root1", "long enough pw", role="admin")
    db.add("ana", "long enough pw")
    for change in (lambda: db.set_role("root1", "therapist"), lambda: db.remove("root1")):
        with pytest.raises(UserError, match="only admin"):
            change()
    db.set_role("ana", "admin")
    db.set_role("root1", "therapist")
    assert db.role("root1") == "therapist" and db.role("ana") == "admin"
    db.remove("root1")
    assert db.role("root1") is None and db.login_key("root1") is None
    with pytest.raises(UserError, match="no user 'bob'"):
        db.set_role("bob", "admin")


def test_upgrade_makes_the_first_account_admin_and_says_so(tmp_path, caplog):
    path = tmp_path / "users.db"
    old = sqlite3.connect(path)  # the schema before roles
    old.execute("CREATE TABLE users (name TEXT PRIMARY KEY, pw_hash TEXT NOT NULL, created_s REAL NOT NULL,"
                " one_time INTEGER NOT NULL DEFAULT 0)")
    for name, created in (("zoe", 100.0), ("bea", 200.0), ("al", 300.0)):
        old.execute("INSERT INTO users VALUES (?, ?, ?, 0)", (name, FAST.hash("long enough pw"), created))
    old.commit()
    old.close()
    with caplog.at_level(logging.WARNING, logger="gazetable.web.users"):
        db = UserDB(path, hasher=FAST)
    assert {u.name: u.role for u in db.list()} == {"zoe": "admin", "bea": "therapist", "al": "therapist"}
    assert "'zoe', the first account, is the admin" in caplog.text
    db.close()
    caplog.clear()
    with caplog.at_level(logging.WARNING, logger="gazetable.web.users"):
        assert UserDB(path, hasher=FAST).role("zoe") == "admin"  # once only
    assert caplog.text == ""


def test_unreadable_db_named(tmp_path):
    bad = tmp_path / "users.db"
    bad.write_bytes(b"this is not sqlite" * 100)
    with pytest.raises(UserError, match="users.db"):
        UserDB(bad, hasher=FAST)


def test_sessions_expire_and_end_with_the_password(tmp_path):
    sm = SessionManager(idle_timeout_s=-1.0)
    token, csrf = sm.create("ana")
    assert token != csrf and sm.get(token) is None  # already idle too long
    db = UserDB(tmp_path / "users.db", hasher=FAST)
    db.add("ana", "long enough pw")
    sm = SessionManager(login_key=db.login_key)
    here, there = sm.create("ana")[0], sm.create("ana")[0]
    assert sm.get(here).user == "ana" and sm.get(there).user == "ana"
    db.set_password("ana", "another long pw")  # e.g. `gazetable user reset` from another process
    sm.renew_key(here)
    assert sm.get(here) is not None and sm.get(there) is None
    assert sm.drop_user("ana") == 1 and sm.get(here) is None
    db.remove("ana")
    assert sm.get(sm.create("ana")[0]) is None  # no account, no login


def test_user_lockout_and_address_backoff_are_logged(caplog):
    limits = LoginLimits(user_failures=3, user_lockout_s=60.0, free_failures=4, window_s=60.0,
                         backoff_base_s=0.2, backoff_max_s=0.4)
    with caplog.at_level(logging.INFO):
        for _ in range(3):
            assert limits.retry_after_s("ana", "10.0.0.1") is None
            limits.failed("ana", "10.0.0.1")
        why, wait = limits.retry_after_s("ana", "10.0.0.2")  # locked from any address
        assert why == "user name locked" and 59 < wait <= 60
        assert "user name 'ana' locked for 60 s after 3 failed logins (the last from 10.0.0.1)" in caplog.text
        limits.failed("bob", "10.0.0.1")  # the 4th failure from that address, another name
        assert "4 failed logins from 10.0.0.1 within 60 s (2 user name(s))" in caplog.text
        why, wait = limits.retry_after_s("carla", "10.0.0.1")
        assert why == "address backoff" and 0 < wait <= 0.2
        assert limits.retry_after_s("carla", "10.0.0.2") is None  # other addresses are not slowed
        time.sleep(wait + 0.01)
        assert limits.retry_after_s("carla", "10.0.0.1") is None  # the wait is over: carla may try
        limits.failed("dan", "10.0.0.1")
        assert 0.2 < limits.retry_after_s("carla", "10.0.0.1")[1] <= 0.4  # doubled
    assert caplog.text.count("login: refused a login as 'carla' from 10.0.0.1 (address backoff)") == 1
    limits.succeeded("ana")
    assert limits.retry_after_s("ana", "10.0.0.2") is None


@pytest.mark.parametrize("target,expected", [
    ("/dashboard/", "/dashboard/"), ("/sessions/3/report", "/sessions/3/report"),
    ("https://evil.example/", "/dashboard/"), ("//evil.example/x", "/dashboard/"),
    ("/\\evil.example", "/dashboard/"), ("dashboard", "/dashboard/"),
])
def test_login_redirect_stays_on_site(target, expected):
    from gazetable.web.app import _safe_next

    assert _safe_next(target) == expected
