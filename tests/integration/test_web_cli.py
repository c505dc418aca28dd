"""`gazetable user add`, `gazetable child erase`, `gazetable report` against a real data directory."""

from __future__ import annotations

import pytest
from typer.testing import CliRunner

from gazetable.cli.main import app
from gazetable.core.types import GazeRay, Marker
from gazetable.service.store import open_store
from gazetable.web.users import UserDB


@pytest.fixture
def cfg(tmp_path):
    data = tmp_path / "data"
    data.mkdir()
    path = tmp_path / "gazetable.toml"
    path.write_text(f'data_dir = "{data}"\n')
    with open_store(data) as store:
        for code in ("AA1", "BB2"):
            sid = store.start_session(child_code=code)
            store.add_marker(sid, Marker(1, "trial_start", "api"))
            store.add_gaze(sid, GazeRay(2, (0.0, 0.0, 300.0), (1.0, 0.0, 0.0), 0.9, "face_centre"))
            store.end_session(sid)
    return path, data


def test_user_add_then_login_works(cfg):
    path, data = cfg
    r = CliRunner().invoke(app, ["user", "add", "ana", "--config", str(path), "--password-stdin"],
                           input="a long password\n")
    assert r.exit_code == 0, r.output
    assert UserDB(data / "users.db").verify("ana", "a long password")
    r = CliRunner().invoke(app, ["user", "add", "ana", "--config", str(path), "--password-stdin"],
                           input="a long password\n")
    assert r.exit_code == 1 and "already exists" in r.output
    r = CliRunner().invoke(app, ["user", "add", "bob", "--config", str(path), "--password-stdin"], input="short\n")
    assert r.exit_code == 1 and "at least 12" in r.output


def test_child_erase_needs_confirmation_and_spares_others(cfg):
    path, data = cfg
    r = CliRunner().invoke(app, ["child", "erase", "AA1", "--config", str(path)], input="AA2\n")
    assert r.exit_code == 1 and "nothing erased" in r.output
    with open_store(data, readonly=True) as store:
        assert {c["code"] for c in store.list_children()} == {"AA1", "BB2"}
    r = CliRunner().invoke(app, ["child", "erase", "AA1", "--config", str(path)], input="AA1\n")
    assert r.exit_code == 0, r.output
    assert "erased child 'AA1'" in r.output and "sessions 1" in r.output
    with open_store(data, readonly=True) as store:
        assert [c["code"] for c in store.list_children()] == ["BB2"]
        (keep,) = store.list_sessions(child_code="BB2")
        assert store.count("markers", keep["id"]) == 1 and store.count("gaze_samples", keep["id"]) == 1
        assert store.list_sessions(child_code="AA1") == []
        (row,) = store.audit_log(child_code="AA1")  # the refused first try left none
        assert row["action"] == "erased" and row["who"].startswith("local:") and "gaze_samples 1" in row["detail"]
    r = CliRunner().invoke(app, ["child", "erase", "AA1", "--config", str(path), "--yes"])
    assert r.exit_code == 1 and "no child 'AA1'" in r.output


def test_report_writes_html_and_names_missing_session(cfg, tmp_path):
    path, _ = cfg
    out = tmp_path / "r.html"
    r = CliRunner().invoke(app, ["report", "1", "--out", str(out), "--config", str(path)])
    assert r.exit_code == 0, r.output
    assert out.read_text().startswith("<!doctype html>") and "Session 1" in out.read_text()
    r = CliRunner().invoke(app, ["report", "77", "--out", str(out), "--config", str(path)])
    assert r.exit_code == 1 and "no session 77" in r.output


def test_user_roles_reset_and_removal_from_the_cli(cfg):
    path, data = cfg

    def run(*args: str, stdin: str | None = None):
        return CliRunner().invoke(app, ["user", *args, "--config", str(path)], input=stdin)

    assert run("add", "boss", "--role", "admin", "--password-stdin", stdin="the boss password\n").exit_code == 0
    assert run("add", "ana", "--password-stdin", stdin="ana's long password\n").exit_code == 0
    r = run("add", "carla", "--role", "chief", "--password-stdin", stdin="carla's long password\n")
    assert r.exit_code == 1 and "role 'chief'" in r.output
    assert run("list").output.splitlines() == ["ana\ttherapist", "boss\tadmin"]
    r = run("role", "boss", "therapist")
    assert r.exit_code == 1 and "only admin" in r.output
    assert run("role", "ana", "admin").exit_code == 0 and run("role", "boss", "therapist").exit_code == 0
    r = run("reset", "boss")
    password = r.output.split("one-time password ")[1].split()[0]
    assert r.exit_code == 0 and UserDB(data / "users.db").verify("boss", password)
    assert run("list").output.splitlines() == ["ana\tadmin", "boss\ttherapist\tone-time password"]
    assert run("remove", "boss").exit_code == 0
    r = run("remove", "ana")
    assert r.exit_code == 1 and "only admin" in r.output
    r = run("remove", "nobody")
    assert r.exit_code == 1 and "no user 'nobody'" in r.output
