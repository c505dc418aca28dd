"""The SQLite store on real files: round trips, migrations, recovery, locking, faults."""

from __future__ import annotations

import json
import os
import shutil
import sqlite3
import subprocess
import sys
import threading

import pytest

from gazetable.core.types import AttentionEstimate, Cue, Episode, GazeRay, Marker, TableObject
from gazetable.service.store import (SCHEMA_VERSION, Store, StoreError, StoreLockedError, open_store)
from gazetable.service.store.schema import MIGRATIONS, SchemaError, migrate


def _ray(i: int, sid: str = "face_left") -> GazeRay:
    return GazeRay(t_ns=1_000_000 * i, origin_mm=(-650.0, 1.5 * i, 300.0), direction=(0.6, 0.0, -0.8),
                   confidence=0.9, sensor_id=sid, source="face", left_direction=(0.6, 0.01, -0.8),
                   right_direction=None, head_direction=(1.0, 0.0, 0.0), head_yaw_deg=3.5, reason="ok")


def test_roundtrip_every_kind(tmp_path):
    with open_store(tmp_path) as s:
        mode = sqlite3.connect(s.path).execute("PRAGMA journal_mode").fetchone()[0]
        assert mode == "wal"
        sid = s.start_session(table_id="t1", child_code="C-01", config={"a": 1}, rig={"version": 1})
        rays = [_ray(i) for i in range(50)]
        for r in rays:
            assert s.add_gaze(sid, r)
        att = AttentionEstimate(t_ns=5, posterior={"robot": 0.7, "elsewhere": 0.3}, map_target="robot",
                                map_probability=0.7, sensor_id="face_left", gaze_confidence=0.8)
        ep = Episode(kind="joint_attention", target="obj1", start_ns=1, end_ns=2_000_000_000, duration_s=2.0,
                     mean_posterior=0.8, cue_id="c1", latency_s=0.5, success=True, caption="looked")
        mk = Marker(t_ns=7, kind="trial_start", source="api", note="n", target_id=None)
        cue = Cue(t_ns=8, who="robot", target_id="obj1", cue_id="c1")
        obj = TableObject(object_id="obj1", label="red cup", centroid_mm=(1.0, 2.0, 3.0), extent_mm=(4.0, 5.0, 6.0),
                          mean_uv=(0.1, 0.2), size_mm=50.0, last_seen_ns=9)
        assert s.add_attention(sid, att) and s.add_episode(sid, ep) and s.add_marker(sid, mk)
        assert s.add_cue(sid, cue) and s.upsert_object(sid, obj)
        s.add_label(sid, "obj1", "blue cup")
        s.flush()
        assert s.gaze_samples(sid) == rays
        assert s.attention(sid) == [att] and s.episodes(sid) == [ep]
        assert s.markers(sid) == [mk] and s.cues(sid) == [cue]
        assert [o.label for o in s.objects(sid)] == ["blue cup"]
        arr = s.gaze_arrays(sid)
        assert arr["origin_mm"].shape == (50, 3) and arr["origin_mm"][10, 1] == pytest.approx(15.0)
        s.end_session(sid, reason="done")
        d = s.session(sid)
        assert d["state"] == "finished" and d["child_code"] == "C-01" and d["config"] == {"a": 1}
        assert d["counts"]["gaze_samples"] == 50
        assert s.list_children()[0]["sessions"] == 1
        assert [x["id"] for x in s.list_sessions(child_code="C-01")] == [sid]
        assert s.list_sessions(child_code="other") == []


def test_child_params_and_calibrations(tmp_path):
    with open_store(tmp_path) as s:
        s.set_child_param("K7", "gaze_calibration", json.dumps({"k": [1, 2]}))
        s.set_child_param("K7", "gaze_calibration", json.dumps({"k": [3]}))
        assert json.loads(s.get_child_param("K7", "gaze_calibration")) == {"k": [3]}
        assert s.get_child_param("K7", "missing") is None
        with pytest.raises(ValueError):
            s.set_child_param("K7", "x", "not json")
        with pytest.raises(ValueError, match="child code"):
            s.ensure_child("Anna Smith")
        cid = s.add_calibration(rig={"version": 1}, rms_px={"face_left": 0.31})
        assert s.calibrations()[0]["id"] == cid and s.calibrations()[0]["rms_px"] == {"face_left": 0.31}


def test_crashed_session_marked_interrupted(tmp_path):
    s = open_store(tmp_path)
    sid = s.start_session(table_id="t")
    for i in range(10):
        s.add_gaze(sid, _ray(i))
    s.close()  # no end_session: as if the process died after the last commit
    with open_store(tmp_path) as s2:
        assert s2.recovered_sessions == [sid]
        d = s2.session(sid)
        assert d["state"] == "interrupted" and "unexpectedly" in d["stop_reason"]
        assert d["end_ns"] == _ray(9).t_ns
        assert s2.count("gaze_samples", sid) == 10


def test_newer_schema_refused(tmp_path):
    open_store(tmp_path).close()
    conn = sqlite3.connect(tmp_path / "gazetable.db")
    conn.execute(f"PRAGMA user_version = {SCHEMA_VERSION + 1}")
    conn.close()
    with pytest.raises(StoreError, match="newer than this gazetable"):
        open_store(tmp_path)
    with pytest.raises(StoreError, match="newer"):
        open_store(tmp_path, readonly=True)


def test_migrations_step_by_step_keep_rows(tmp_path):
    conn = sqlite3.connect(tmp_path / "m.db", isolation_level=None)
    assert migrate(conn, source="m.db") == 0
    conn.execute("INSERT INTO children (code, created) VALUES ('A', 'now')")
    n = len(MIGRATIONS)
    v2 = MIGRATIONS + ("ALTER TABLE children ADD COLUMN birth_year INTEGER;",)
    assert migrate(conn, source="m.db", migrations=v2) == n
    assert conn.execute("PRAGMA user_version").fetchone()[0] == n + 1
    assert conn.execute("SELECT code, birth_year FROM children").fetchall() == [("A", None)]
    broken = v2 + ("CREATE TABLE children (x);",)
    with pytest.raises(SchemaError, match=f"version {n + 2} failed"):
        migrate(conn, source="m.db", migrations=broken)
    assert conn.execute("PRAGMA user_version").fetchone()[0] == n + 1  # rolled back whole


def test_not_a_database(tmp_path):
    (tmp_path / "gazetable.db").write_bytes(b"garbage" * 1000)
    with pytest.raises(StoreError, match="gazetable.db"):
        open_store(tmp_path)


def test_second_writer_refused_naming_pid(tmp_path):
    with open_store(tmp_path):
        with pytest.raises(StoreLockedError, match=f"process {os.getpid()}") as ei:
            open_store(tmp_path)
        assert ei.value.pid == os.getpid()
        # A reader (the report command) is still allowed next to the daemon.
        with open_store(tmp_path, readonly=True) as r:
            assert r.list_sessions() == []
    open_store(tmp_path).close()  # released on close


def test_lock_released_when_holder_dies(tmp_path):
    code = ("import sys,time; from gazetable.service.store import open_store; open_store(sys.argv[1]);"
            "print('ok', flush=True); time.sleep(60)")
    p = subprocess.Popen([sys.executable, "-c", code, str(tmp_path)], stdout=subprocess.PIPE, text=True)
    try:
        assert p.stdout.readline().strip() == "ok"
        with pytest.raises(StoreLockedError, match=f"process {p.pid}"):
            open_store(tmp_path)
    finally:
        p.kill()
        p.wait()
    open_store(tmp_path).close()


def test_bad_rows_do_not_cost_neighbours(tmp_path):
    with open_store(tmp_path) as s:
        sid = s.start_session()
        s.add_gaze(sid, _ray(0))
        s.add_gaze(999, _ray(1))  # no such session: a foreign-key violation
        s.add_gaze(sid, _ray(2))
        s.flush()
        assert s.count("gaze_samples", sid) == 2
        assert s.writer.rows_bad == 1


def test_full_disk_stops_cleanly_with_message(tmp_path):
    messages: list[str] = []
    got = threading.Event()

    def on_fatal(msg: str) -> None:
        messages.append(msg)
        got.set()

    s = open_store(tmp_path, on_fatal=on_fatal)
    sid = s.start_session()
    s.flush()
    s.close()
    s = open_store(tmp_path, on_fatal=on_fatal, max_page_count=sqlite3.connect(
        tmp_path / "gazetable.db").execute("PRAGMA page_count").fetchone()[0] + 2)
    sid = s.start_session()
    for i in range(20000):
        if not s.add_gaze(sid, _ray(i)):
            break
    s.flush()
    assert got.wait(10)
    assert "disk is full" in messages[0] and str(tmp_path) in messages[0]
    assert not s.add_gaze(sid, _ray(0))  # refused from now on, counted
    assert s.writer.rows_dropped > 0
    s.end_session(sid, state="interrupted", reason=messages[0])  # marking still fits
    s.close()
    with open_store(tmp_path, readonly=True) as r:
        d = r.session(sid)
        assert d["state"] == "interrupted" and "disk is full" in d["stop_reason"]


def test_erase_child_leaves_others(tmp_path):
    with open_store(tmp_path) as s:
        a = s.start_session(child_code="A1")
        b = s.start_session(child_code="B2")
        for sid in (a, b):
            for i in range(5):
                s.add_gaze(sid, _ray(i))
            s.add_marker(sid, Marker(t_ns=1, kind="reward", source="api"))
        s.set_child_param("A1", "prior", "{}")
        s.flush()
        removed = s.erase_child("A1", who="admin1")
        assert removed["gaze_samples"] == 5 and removed["sessions"] == 1 and removed["children"] == 1
        assert removed["child_params"] == 1
        assert [c["code"] for c in s.list_children()] == ["B2"]
        assert s.session(a) is None and s.count("gaze_samples", b) == 5
        with pytest.raises(KeyError, match="A1"):
            s.erase_child("A1", who="admin1")
        (row,) = s.audit_log()  # the failed second erasure left no row
        assert (row["who"], row["action"], row["child_code"]) == ("admin1", "erased", "A1")
        assert "gaze_samples 5" in row["detail"] and "sessions 1" in row["detail"]


def test_audit_log_is_append_only_and_filtered(tmp_path):
    from gazetable.service.store.audit import parse_since

    with open_store(tmp_path) as s:
        sid = s.start_session(child_code="A1")
        s.add_audit(who="ana", action="viewed_session", child_code="A1", session_id=sid)
        s.add_audit(who="ana", action="exported", child_code="B2", session_id=99, detail="csv")
        s.add_calibration(rig={"version": 1}, rms_px={"face_left": 0.3})
        with pytest.raises(ValueError, match="audit action 'peeked'"):
            s.add_audit(who="ana", action="peeked")
        rows = s.audit_log()
        assert [r["action"] for r in rows] == ["viewed_session", "exported", "calibrated"]
        assert rows[2]["who"].startswith("local:") and "face_left" in rows[2]["detail"]
        assert [r["session_id"] for r in s.audit_log(child_code="A1")] == [sid]
        assert s.audit_log(since_s=parse_since("2999-01-01")) == []
        assert len(s.audit_log(since_s=parse_since("2000-01-01T00:00+00:00"))) == 3
        assert [r["action"] for r in s.audit_log(limit=1)] == ["calibrated"]
        with pytest.raises(ValueError, match="since: 'yesterday'"):
            parse_since("yesterday")
    conn = sqlite3.connect(tmp_path / "gazetable.db")
    for sql in ("UPDATE audit SET who='nobody'", "DELETE FROM audit"):
        with pytest.raises(sqlite3.DatabaseError, match="append-only"):
            conn.execute(sql)
    assert conn.execute("SELECT count(*) FROM audit").fetchone()[0] == 3


def test_data_dir_that_cannot_be_created(tmp_path):
    (tmp_path / "file").write_text("x")
    with pytest.raises(StoreError, match="is not writable") as ei:
        open_store(tmp_path / "file" / "data")
    assert str(tmp_path / "file" / "data") in str(ei.value)


@pytest.mark.skipif(os.geteuid() != 0 or shutil.which("runuser") is None,
                    reason="needs root to run a child as an unprivileged user (root ignores permissions)")
def test_read_only_data_dir_message(tmp_path):
    d = tmp_path / "ro"
    d.mkdir()
    os.chmod(tmp_path, 0o755)
    os.chmod(d, 0o555)
    code = ("from gazetable.service.store import open_store, StoreError\n"
            f"try:\n open_store({str(d)!r})\nexcept StoreError as e:\n print(e)\n")
    env = dict(os.environ, PYTHONDONTWRITEBYTECODE="1", HOME="/tmp")
    p = subprocess.run(["runuser", "-u", "nobody", "--", sys.executable, "-c", code], capture_output=True,
                       text=True, env=env, timeout=60)
    if "Permission denied" in p.stderr and "python" in p.stderr.lower() and not p.stdout:
        pytest.skip(f"nobody cannot run this venv's python: {p.stderr.strip()[:200]}")
    assert "is not writable" in p.stdout and str(d) in p.stdout, p.stdout + p.stderr
