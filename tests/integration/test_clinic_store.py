"""Replication of real stores (SQLite files) to a real PostgreSQL server started here: exactly
once across an outage and a process killed mid-transaction, pauses (a newer clinic schema, a
second machine with one table id), tombstones both ways, a child's calibration and prior
following, retention, and a backup restored with pg_dump / pg_restore."""

from __future__ import annotations

import json
import socket
import sqlite3
import subprocess
import sys
import textwrap
import time
from collections.abc import Iterator
from pathlib import Path

import psycopg
import pytest
from psycopg.conninfo import conninfo_to_dict

from gazetable.core.types import AttentionEstimate, Episode, GazeRay
from gazetable.service.attention.prior import PRIOR_KEY, ObjectPrior
from gazetable.service.clinic import pg, pgschema, queries
from gazetable.service.clinic.client import Clinic
from gazetable.service.clinic.follow import GAZE_MODEL_KEY, ORIGIN, follow_child
from gazetable.service.clinic.replicate import Replicator
from gazetable.service.clinic.settings import ClinicConfig
from gazetable.service.store import Store, open_store
from gazetable.service.store.replicated import REPLICATED
from gazetable.service.store.schema import SCHEMA_VERSION
from tests import pgserver
from tests.procs import Output, child_env, python_script

pytestmark = pytest.mark.skipif(pgserver.unavailable() is not None, reason=str(pgserver.unavailable()))
DEADLINE_S = 60.0  # 3x margin over what a loaded two-core machine needs


@pytest.fixture(scope="module")
def server() -> Iterator[pgserver.PgServer]:
    srv = pgserver.PgServer()
    try:
        yield srv
    finally:
        srv.close()


@pytest.fixture
def cfg(server: pgserver.PgServer) -> Iterator[ClinicConfig]:
    """A fresh clinic database per test (``clinic init`` run on it)."""
    name = f"c{time.monotonic_ns()}"
    with psycopg.connect(server.dsn("postgres"), password=pgserver.PASSWORD, autocommit=True) as c:
        c.execute(f"CREATE DATABASE {name}")
    out = ClinicConfig(dsn=server.dsn(name), password_file=server.password_file, poll_s=0.1)
    with pg.connect(out, autocommit=True) as c:
        pgschema.init_clinic(c)
    yield out


def _ray(t: int) -> GazeRay:
    return GazeRay(t, (-650.0, 0.0, 300.0), (1.0, 0.0, -0.3), 0.9, "face_centre")


def _fill(store: Store, sid: int, n: int, *, t0: int = 0) -> None:
    for i in range(t0, t0 + n):
        store.add_gaze(sid, _ray(i))
        store.add_attention(sid, AttentionEstimate(i, {"robot": 0.8, "elsewhere": 0.2}, "robot", 0.8))
    store.add_episode(sid, Episode("eye_contact", "robot", t0, t0 + n, 1.0, 0.9))
    store.flush()


def _wait(what: str, cond, *, timeout_s: float = DEADLINE_S) -> None:
    deadline = time.monotonic() + timeout_s
    while not cond():
        if time.monotonic() > deadline:
            raise AssertionError(f"{what}: not within {timeout_s:.0f} s")
        time.sleep(0.1)


def _pairs(cfg: ClinicConfig, table_id: str) -> dict[str, list[int]]:
    """Every (table, local id) the clinic holds of one table, by replicated table (with repeats)."""
    with pg.connect(cfg, autocommit=True) as c:
        return {r.name: [int(x[0]) for x in c.execute(f"SELECT local_id FROM gazetable.{r.name} WHERE table_id = %s "
                                                      "ORDER BY local_id", (table_id,))]
                for r in REPLICATED if not r.key}


def _local(path: Path) -> dict[str, list[int]]:
    with sqlite3.connect(path) as c:
        return {r.name: [int(x[0]) for x in c.execute(f"SELECT rowid FROM {r.name} ORDER BY rowid")]
                for r in REPLICATED if not r.key}


def _caught_up(r: Replicator) -> bool:
    st = r.status()
    return st["state"] == "replicating" and st["backlog_rows"] == 0


def test_exactly_once_across_an_outage(server, cfg, tmp_path):
    with open_store(tmp_path) as store:
        sid = store.start_session(table_id="tA", child_code="C1")
        _fill(store, sid, 300)
        r = Replicator(store, cfg, table_id="tA").start()
        try:
            _wait("first catch-up", lambda: _caught_up(r))
            server.stop()
            _fill(store, sid, 200, t0=300)  # the session goes on while the clinic is down
            store.add_correction(sid, t_ns=310, user="ther", kind="was", system_target="robot", target="cup")
            store.add_note(sid, user="ther", text="looked at the cup")
            store.end_session(sid)
            store.put_summary(sid, html="<p>1</p>", pdf=b"%PDF-1 first", indices={"robot": 0.5})
            store.put_summary(sid, html="<p>2</p>", pdf=b"%PDF-1 \x00\xff second", indices={"robot": 0.4})
            _wait("the outage noticed", lambda: r.status()["state"] == "down")
            server.start()
            _wait("catch-up after the outage", lambda: _caught_up(r) and _pairs(cfg, "tA")["gaze_samples"][-1:] == [500])
        finally:
            r.stop()
        local = _local(store.path)
    assert _pairs(cfg, "tA") == local  # every pair once: none lost, none twice
    assert len(local["gaze_samples"]) == 500
    with pg.connect(cfg, autocommit=True) as c:
        state = c.execute("SELECT state FROM gazetable.sessions WHERE table_id = 'tA'").fetchone()[0]
        (status,) = queries.status(c)
    assert state == "finished" and status["backlog_rows"] == 0 and status["host"] == socket.gethostname()
    with pg.connect(cfg, autocommit=True) as c:  # the therapist's rows too; a replaced summary is the newest
        assert c.execute("SELECT target FROM gazetable.corrections WHERE table_id = 'tA'").fetchall() == [("cup",)]
        assert c.execute("SELECT text FROM gazetable.notes WHERE table_id = 'tA'").fetchall() == [("looked at the cup",)]
        assert c.execute("SELECT local_id, html, pdf FROM gazetable.summaries WHERE table_id = 'tA'").fetchall() == [
            (sid, "<p>2</p>", b"%PDF-1 \x00\xff second")]
    with sqlite3.connect(tmp_path / "gazetable.db") as c:  # the position is kept in the table's own store
        assert dict(c.execute("SELECT key, value FROM repl_state"))["pos:gaze_samples"] == "500"


def test_the_clinic_store_down_at_start_then_back(server, cfg, tmp_path):
    server.stop()
    try:
        with open_store(tmp_path) as store:
            sid = store.start_session(table_id="tD", child_code="C1")
            r = Replicator(store, cfg, table_id="tD").start()
            try:
                _fill(store, sid, 120)  # the session stores while the clinic store was never reached
                _wait("the outage noticed", lambda: r.status()["state"] == "down")
                server.start()
                _wait("caught up once the store is back",
                      lambda: _caught_up(r) and _pairs(cfg, "tD")["gaze_samples"][-1:] == [120])
            finally:
                r.stop()
            assert _pairs(cfg, "tD") == _local(store.path)
    finally:
        if not _server_up(server):
            server.start()


def _server_up(server: pgserver.PgServer) -> bool:
    try:
        with psycopg.connect(server.dsn("postgres"), password=pgserver.PASSWORD, connect_timeout=2):
            return True
    except psycopg.OperationalError:
        return False


_KILLED_CHILD = textwrap.dedent("""
    import sys, json
    from gazetable.core.types import GazeRay
    from gazetable.service.clinic.replicate import Replicator
    from gazetable.service.clinic.settings import ClinicConfig
    from gazetable.service.store import open_store
    cfg = ClinicConfig.model_validate_json(sys.argv[2])
    store = open_store(sys.argv[1])
    sid = store.start_session(table_id="tK")
    ray = lambda t: GazeRay(t, (-650.0, 0.0, 300.0), (1.0, 0.0, -0.3), 0.9, "face_centre")
    for i in range(100):
        store.add_gaze(sid, ray(i))
    store.flush()
    r = Replicator(store, cfg, table_id="tK").start()
    print("started", flush=True)
    sys.stdin.readline()
    for i in range(100, 400):
        store.add_gaze(sid, ray(i))
    store.flush()
    print("written", flush=True)
    sys.stdin.readline()
""")


def test_a_batch_killed_mid_transaction_is_applied_exactly_once(cfg, tmp_path):
    """The clinic's row of this table is locked, so the replicator's batch waits inside its
    transaction after inserting its rows; the process is SIGKILLed there."""
    with python_script(_KILLED_CHILD, str(tmp_path), cfg.model_dump_json(), stdin=subprocess.PIPE,
                       stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=child_env()) as proc:
        out = Output(proc)
        out.wait_for("started")
        _wait("the first 100 rows", lambda: len(_pairs(cfg, "tK")["gaze_samples"]) == 100)
        with pg.connect(cfg) as lock:  # an open transaction holding the row
            lock.execute("SELECT 1 FROM gazetable.tables WHERE table_id = 'tK' FOR UPDATE")
            proc.stdin.write("\n")
            proc.stdin.flush()
            out.wait_for("written")

            def blocked() -> bool:
                with pg.connect(cfg, autocommit=True) as c:
                    return c.execute("SELECT count(*) FROM pg_stat_activity WHERE wait_event_type = 'Lock' AND "
                                     "backend_xid IS NOT NULL AND query LIKE 'UPDATE gazetable.tables%%'"
                                     ).fetchone()[0] == 1
            _wait("the batch waiting on the lock", blocked)
            proc.kill()
            proc.wait(10)
            lock.rollback()
    _wait("the killed transaction rolled back", lambda: len(_pairs(cfg, "tK")["gaze_samples"]) == 100)
    with open_store(tmp_path) as store:
        assert store.recovered_sessions == [1]
        r = Replicator(store, cfg, table_id="tK").start()
        try:
            _wait("catch-up after the kill", lambda: _caught_up(r))
        finally:
            r.stop()
        local = _local(store.path)
    got = _pairs(cfg, "tK")
    assert got == local and got["gaze_samples"] == list(range(1, 401))


def test_a_newer_clinic_schema_pauses_and_local_work_goes_on(cfg, tmp_path):
    with pg.connect(cfg, autocommit=True) as c:
        c.execute("UPDATE gazetable.clinic_meta SET value = %s WHERE key = 'store_version'", (str(SCHEMA_VERSION + 1),))
    with open_store(tmp_path) as store:
        r = Replicator(store, cfg, table_id="tN").start()
        try:
            _wait("paused", lambda: r.status()["state"] == "paused")
            assert "newer than this table's gazetable" in r.status()["message"]
            assert "upgrade gazetable on this table" in r.status()["message"]
            sid = store.start_session(table_id="tN")
            _fill(store, sid, 50)  # the session stores locally
            assert store.count("gaze_samples", sid) == 50
            with pg.connect(cfg, autocommit=True) as c:
                c.execute("UPDATE gazetable.clinic_meta SET value = %s WHERE key = 'store_version'",
                          (str(SCHEMA_VERSION),))
            r.wake()
            _wait("resumed after the upgrade", lambda: _caught_up(r))
        finally:
            r.stop()
    assert len(_pairs(cfg, "tN")["gaze_samples"]) == 50


def test_two_machines_with_one_table_id_are_refused_with_both_names(cfg, tmp_path):
    with open_store(tmp_path / "a") as a, open_store(tmp_path / "b") as b:
        ra = Replicator(a, cfg, table_id="room2", host="pc-a").start()
        try:
            _wait("the first machine", lambda: _caught_up(ra))
            rb = Replicator(b, cfg, table_id="room2", host="pc-b").start()
            try:
                _wait("the second refused", lambda: rb.status()["state"] == "paused")
            finally:
                rb.stop()
        finally:
            ra.stop()
    msg = rb.status()["message"]
    assert "'room2'" in msg and "'pc-a'" in msg and "'pc-b'" in msg and "another table_id" in msg


def test_erasure_travels_both_ways_and_the_child_is_refused_afterwards(cfg, tmp_path):
    stores = {t: open_store(tmp_path / t) for t in ("tA", "tB")}
    reps = {}
    try:
        for t, s in stores.items():
            sid = s.start_session(table_id=t, child_code="C1")
            _fill(s, sid, 20)
            s.end_session(sid)
            s.start_session(table_id=t, child_code="C9")  # another child, running at both
            reps[t] = Replicator(s, cfg, table_id=t).start()
        for r in reps.values():
            _wait("replicated", lambda: _caught_up(r))
        stores["tA"].erase_child("C1", who="admin1")  # erased at table A
        _wait("tombstone applied at table B", lambda: not any(c["code"] == "C1" for c in stores["tB"].list_children()))
        with pg.connect(cfg, autocommit=True) as c:
            left = c.execute("SELECT count(*) FROM gazetable.gaze_samples WHERE child_code = 'C1'").fetchone()[0]
            tomb = c.execute("SELECT who, origin FROM gazetable.tombstones WHERE child_code = 'C1'").fetchone()
            kept = c.execute("SELECT count(*) FROM gazetable.sessions WHERE child_code = 'C9'").fetchone()[0]
        assert left == 0 and tomb == ("admin1", "tA") and kept == 2
        assert [a["who"] for a in stores["tB"].audit_log(child_code="C1") if a["action"] == "erased"] == ["clinic:admin1"]
        with pytest.raises(ValueError, match="was erased on"):
            stores["tB"].ensure_child("C1")
    finally:
        for r in reps.values():
            r.stop()
        for s in stores.values():
            s.close()
    # A third table that was offline still holds rows of C1: the clinic refuses them, and the
    # table erases the child at its first connection.
    with open_store(tmp_path / "tC") as late:
        sid = late.start_session(table_id="tC", child_code="C1")
        _fill(late, sid, 10)
        late.end_session(sid)
        r = Replicator(late, cfg, table_id="tC").start()
        try:
            _wait("caught up", lambda: _caught_up(r))
            assert late.list_children() == []
        finally:
            r.stop()
    with pg.connect(cfg, autocommit=True) as c:
        assert c.execute("SELECT count(*) FROM gazetable.sessions WHERE child_code = 'C1'").fetchone()[0] == 0


def _prior(n: int, *, seed: float) -> ObjectPrior:
    p = ObjectPrior()
    for i in range(n):
        p.learn((0.1 * seed, -0.05 * i), 40.0 + i, others=[((0.0, 0.1), 30.0)])
    return p


def test_a_child_follows_calibration_newest_and_prior_merged(cfg, tmp_path):
    clinic = Clinic(cfg, where="test")
    a, b = open_store(tmp_path / "tA"), open_store(tmp_path / "tB")
    reps = [Replicator(a, cfg, table_id="tA").start(), Replicator(b, cfg, table_id="tB").start()]
    try:
        a.set_child_param("C1", GAZE_MODEL_KEY, json.dumps({"a0": 2.2, "a1": 0.05, "b0": 2.9, "b1": -0.02}))
        a.set_child_param("C1", PRIOR_KEY, _prior(3, seed=1).to_json())
        b.set_child_param("C1", PRIOR_KEY, _prior(2, seed=2).to_json())
        for r in reps:
            _wait("replicated", lambda: _caught_up(r))
        forgotten: list[str] = []
        got = follow_child(b, clinic, "C1", table_id="tB", on_changed=lambda code, key: forgotten.append(key))
        assert got.source == "clinic" and got.taken[GAZE_MODEL_KEY] == "table tA"
        cal = json.loads(b.get_child_param("C1", GAZE_MODEL_KEY))
        assert cal["a0"] == 2.2 and cal[ORIGIN]["table"] == "tA"
        merged = ObjectPrior.from_json(b.get_child_param("C1", PRIOR_KEY), where="b")
        assert len(merged.samples) == 5 and len(set(merged.ids)) == 5 and sorted(forgotten) == sorted(
            [GAZE_MODEL_KEY, PRIOR_KEY])
        for r in reps:
            r.wake()
            _wait("replicated", lambda: _caught_up(r))
        again = follow_child(b, clinic, "C1", table_id="tB")  # the union is idempotent
        assert again.taken[PRIOR_KEY].startswith("this table (5 samples")
        follow_child(a, clinic, "C1", table_id="tA")
        assert len(ObjectPrior.from_json(a.get_child_param("C1", PRIOR_KEY), where="a").samples) == 5
        a.set_child_param("C1", GAZE_MODEL_KEY, json.dumps({"a0": 2.4, "a1": 0.05, "b0": 2.9, "b1": -0.02}))

        def sent() -> bool:
            with pg.connect(cfg, autocommit=True) as c:
                return c.execute("SELECT value_json FROM gazetable.child_params WHERE table_id = 'tA' AND key = %s",
                                 (GAZE_MODEL_KEY,)).fetchone()[0].startswith('{"a0": 2.4')
        _wait("the new calibration replicated", sent)
        assert follow_child(b, clinic, "C1", table_id="tB").taken[GAZE_MODEL_KEY] == "table tA"
        assert json.loads(b.get_child_param("C1", GAZE_MODEL_KEY))["a0"] == 2.4  # the newest by server order
    finally:
        for r in reps:
            r.stop()
        a.close()
        b.close()
    down = Clinic(ClinicConfig(dsn="postgresql://nobody@/none?host=/nonexistent", connect_timeout_s=1), where="t")
    with open_store(tmp_path / "tB") as b:
        got = follow_child(b, down, "C1", table_id="tB")
    assert got.source == "local" and "using this table's own" in got.message


def test_retention_deletes_old_gaze_rows_and_keeps_summaries(cfg, tmp_path):
    with pg.connect(cfg, autocommit=True) as c:
        queries.set_retention(c, 1)
    with open_store(tmp_path) as store:
        old = store.start_session(table_id="tR", child_code="C1")
        _fill(store, old, 30)
        store.end_session(old)
        new = store.start_session(table_id="tR", child_code="C1")
        _fill(store, new, 30)
        store.writer.call(lambda conn: conn.execute("UPDATE sessions SET started = ? WHERE id = ?",
                                                    ("2020-01-01T10:00:00+00:00", old)))
        r = Replicator(store, cfg, table_id="tR").start()
        try:
            _wait("replicated and pruned here", lambda: _caught_up(r) and store.count("gaze_samples", old) == 0)
            assert store.count("gaze_samples", new) == 30 and store.count("episodes", old) == 1
        finally:
            r.stop()
    with pg.connect(cfg, autocommit=True) as c:
        by_session = dict(c.execute("SELECT session_id, count(*) FROM gazetable.gaze_samples GROUP BY 1").fetchall())
        episodes = c.execute("SELECT count(*) FROM gazetable.episodes").fetchone()[0]
    assert by_session == {new: 30} and episodes == 2


def test_backup_restore_and_the_tables_send_what_was_lost(server, cfg, tmp_path):
    dump = tmp_path / "clinic.dump"
    dbname = conninfo_to_dict(cfg.dsn)["dbname"]
    env = child_env(PGPASSWORD=pgserver.PASSWORD)
    with open_store(tmp_path / "t") as store:
        sid = store.start_session(table_id="tS", child_code="C1")
        _fill(store, sid, 40)
        r = Replicator(store, cfg, table_id="tS").start()
        try:
            _wait("replicated", lambda: _caught_up(r))
            subprocess.run([str(server.tool("pg_dump")), "-Fc", "-f", str(dump), "-d", cfg.dsn], check=True, env=env,
                           timeout=120)
            _fill(store, sid, 40, t0=40)  # after the backup
            _wait("replicated", lambda: _caught_up(r) and len(_pairs(cfg, "tS")["gaze_samples"]) == 80)
        finally:
            r.stop()
        with psycopg.connect(server.dsn("postgres"), password=pgserver.PASSWORD, autocommit=True) as c:
            c.execute(f"DROP DATABASE {dbname} WITH (FORCE)")
            c.execute(f"CREATE DATABASE {dbname}")
        subprocess.run([str(server.tool("pg_restore")), "-d", cfg.dsn, str(dump)], check=True, env=env, timeout=120)
        assert len(_pairs(cfg, "tS")["gaze_samples"]) == 40  # the backup's state
        r = Replicator(store, cfg, table_id="tS").start()
        try:
            _wait("re-sent after the restore", lambda: _caught_up(r) and len(_pairs(cfg, "tS")["gaze_samples"]) == 80)
        finally:
            r.stop()
        assert _pairs(cfg, "tS") == _local(store.path)


def test_clinic_cli_init_status_retention(cfg, tmp_path):
    cfg_file = tmp_path / "c.toml"
    cfg_file.write_text(f'data_dir = "{tmp_path / "d"}"\n[clinic]\ndsn = "{cfg.dsn}"\npassword_file = '
                        f'"{cfg.password_file}"\n', encoding="utf-8")
    run = [sys.executable, "-m", "gazetable", "clinic"]
    out = subprocess.run([*run, "init", "-c", str(cfg_file), "--retention-months", "24"], capture_output=True,
                         text=True, env=child_env(), timeout=120)
    assert out.returncode == 0 and "clinic 1 -> 1" in out.stdout, out.stderr
    with open_store(tmp_path / "d") as store:
        r = Replicator(store, cfg, table_id="tQ").start()
        try:
            _wait("replicated", lambda: _caught_up(r))
        finally:
            r.stop()
    out = subprocess.run([*run, "status", "-c", str(cfg_file), "--json"], capture_output=True, text=True,
                         env=child_env(), timeout=120)
    doc = json.loads(out.stdout)
    assert doc["schema"] == "ok" and doc["retention_months"] == 24 and [t["table_id"] for t in doc["tables"]] == ["tQ"]
    bad = tmp_path / "bad.toml"
    bad.write_text('[clinic]\ndsn = "postgresql://u:secret@db/clinic"\n', encoding="utf-8")
    out = subprocess.run([sys.executable, "-m", "gazetable", "config", "check", str(bad)], capture_output=True,
                         text=True, env=child_env(), timeout=120)
    assert out.returncode == 1 and "clinic.dsn" in out.stderr and "password_file" in out.stderr
