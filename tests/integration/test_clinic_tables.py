"""Two tables of a clinic, each ``gazetable run`` in its own process on the observation-level
twin, linked through ``gazetable router`` over mutual TLS and replicating to a PostgreSQL
server started here; the supervisor screen (``gazetable supervisor``) in a third process.

One run of both tables covers replication, the router's access control, the clinic store down
for 10 s mid-session and a table killed with SIGKILL mid-session; a second run covers a child
calibrated at table A taking that calibration to table B, the erasure of a child reaching both
tables, and the supervisor's pages. Exactly once is checked pair by pair: every (table, local
id) of every replicated table at the clinic against the rows of each table's SQLite file.
"""

from __future__ import annotations

import json
import re
import sqlite3
import subprocess
import sys
import time
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

import httpx
import psycopg
import pytest
import zenoh
from typer.testing import CliRunner

from gazetable.cli.main import app
from gazetable.service.bus import TlsFiles, client_config
from gazetable.service.store.replicated import REPLICATED
from tests import pgserver
from tests.procs import Output, child_env, free_port, stop

pytestmark = pytest.mark.skipif(pgserver.unavailable() is not None, reason=str(pgserver.unavailable()))
DEADLINE_S = 90.0  # 3x what a loaded two-core machine needs for a daemon to start and replicate
GAZETABLE = [sys.executable, "-m", "gazetable"]


@dataclass
class Clinic:
    root: Path
    server: pgserver.PgServer
    certs: Path
    router: str  # the router's TLS endpoint

    def tls(self, name: str) -> TlsFiles:
        return TlsFiles(ca=str(self.certs / "ca.pem"), cert=str(self.certs / f"{name}.pem"),
                        key=str(self.certs / f"{name}.key"))

    def sql(self, query: str, *args: object) -> list[tuple]:
        with psycopg.connect(self.server.dsn(), password=pgserver.PASSWORD, autocommit=True) as c:
            return c.execute(query, args).fetchall()

    def config(self, table: str, *, child: str | None = None, cert: str | None = None, clinic: bool = True,
               extra: str = "") -> Path:
        """A table's config: the twin's one small sensor, its robot's loopback listener, the router."""
        cert = cert or table
        lines = [f'table_id = "{table}"', f'data_dir = "{self.root / table}"', extra]
        if child:
            lines += ["[session]", f'child_code = "{child}"']
        lines += ["[zenoh]", f'listen = ["tcp/127.0.0.1:{free_port()}"]', f'connect = ["{self.router}"]',
                  "[zenoh.tls]", f'ca = "{self.certs / "ca.pem"}"', f'cert = "{self.certs / cert}.pem"',
                  f'key = "{self.certs / cert}.key"',
                  '[[devices]]', 'kind = "twin"', 'name = "twin"', '[[devices.streams]]', 'sensor_id = "oak_child"',
                  'role = "child_depth"', 'width = 640', 'height = 400', 'fps = 15']
        if clinic:
            lines += ["[clinic]", f'dsn = "{self.server.dsn()}"', f'password_file = "{self.server.password_file}"']
        path = self.root / f"{table}-{child or 'none'}.toml"
        path.write_text("\n".join(lines) + "\n", encoding="utf-8")
        return path


@pytest.fixture(scope="module")
def clinic(tmp_path_factory: pytest.TempPathFactory) -> Iterator[Clinic]:
    root = tmp_path_factory.mktemp("clinic")
    certs = root / "certs"
    cli = CliRunner()
    for args in (["init"], ["issue", "router", "--role", "router", "--host", "127.0.0.1"],
                 ["issue", "tA", "--role", "table"], ["issue", "tB", "--role", "table"],
                 ["issue", "armA", "--role", "robot", "--table", "tA"], ["issue", "screen", "--role", "supervisor"],
                 ["issue", "tC", "--role", "table", "--days", "-1"]):
        r = cli.invoke(app, ["certs", *args, "--dir", str(certs)])
        assert r.exit_code == 0, r.output
    server = pgserver.PgServer()
    endpoint = f"tls/127.0.0.1:{free_port()}"
    router = subprocess.Popen([*GAZETABLE, "router", "--dir", str(certs), "--router", "router", "--listen", endpoint],
                              stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True, env=child_env())
    try:
        Output(router).wait_for("listening on", timeout_s=DEADLINE_S)
        env = Clinic(root=root, server=server, certs=certs, router=endpoint)
        init = subprocess.run([*GAZETABLE, "clinic", "init", "-c", str(env.config("tA"))], capture_output=True,
                              text=True, env=child_env(), timeout=DEADLINE_S)
        assert init.returncode == 0, init.stderr
        yield env
    finally:
        stop(router, timeout_s=10)
        server.close()


def _run(config: Path, *args: str) -> tuple[subprocess.Popen[str], Output]:
    proc = subprocess.Popen([*GAZETABLE, "run", "--config", str(config), "--gaze", "observation", "--no-web", *args],
                            stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True, env=child_env())
    return proc, Output(proc)


def _wait(what: str, cond, *, timeout_s: float = DEADLINE_S, out: Output | None = None) -> None:
    deadline = time.monotonic() + timeout_s
    while not cond():
        if time.monotonic() > deadline:
            raise AssertionError(f"{what}: not within {timeout_s:.0f} s" + (f"\n{out.text()[-3000:]}" if out else ""))
        time.sleep(0.2)


def _count(clinic: Clinic, table: str) -> int:
    return int(clinic.sql("SELECT count(*) FROM gazetable.gaze_samples WHERE table_id = %s", table)[0][0])


def _store(clinic: Clinic, table: str) -> sqlite3.Connection:
    return sqlite3.connect(f"file:{clinic.root / table / 'gazetable.db'}?mode=ro", uri=True)


def _assert_exactly_once(clinic: Clinic, table: str) -> None:
    """Every row of the table's store is at the clinic once, and the clinic has no other."""
    with _store(clinic, table) as local:
        for spec in REPLICATED:
            if spec.key:  # replaced rows: the clinic holds each natural key's current row
                continue
            mine = [r[0] for r in local.execute(f"SELECT rowid FROM {spec.name} ORDER BY rowid")]
            theirs = [r[0] for r in clinic.sql(f"SELECT local_id FROM gazetable.{spec.name} WHERE table_id = %s "
                                               "ORDER BY local_id", table)]
            assert theirs == mine, f"{table}.{spec.name}: clinic {len(theirs)} rows, table {len(mine)}"
        states = dict(local.execute("SELECT id, state FROM sessions"))
    assert dict(clinic.sql("SELECT local_id, state FROM gazetable.sessions WHERE table_id = %s", table)) == states


def _subscribe(session: zenoh.Session, key: str) -> list[str]:
    got: list[str] = []
    session.declare_subscriber(key, lambda s: got.append(str(s.key_expr)))
    return got


def test_two_tables_replicate_through_outages_and_a_child_follows(clinic: Clinic) -> None:
    (clinic.root / "tA").mkdir()  # child C1 calibrated at table A, as the wizard does it
    subprocess.run([*GAZETABLE, "calibrate", "gaze", "--twin", "--child", "C1", "--store",
                    str(clinic.root / "tA" / "gazetable.db")], cwd=clinic.root, check=True, capture_output=True,
                   env=child_env(), timeout=DEADLINE_S)
    cfg_a, cfg_b = clinic.config("tA", child="C1"), clinic.config("tB", child="C2")
    (a, out_a), (b, out_b) = _run(cfg_a), _run(cfg_b)
    try:
        _wait("both tables replicating", lambda: _count(clinic, "tA") > 0 and _count(clinic, "tB") > 0, out=out_a)

        # The links: the supervisor hears both tables; table B's certificate cannot publish as
        # table A; A's robot can; without a certificate nothing connects.
        with zenoh.open(client_config([clinic.router], tls=clinic.tls("screen"))) as screen, \
                zenoh.open(client_config([clinic.router], tls=clinic.tls("tB"))) as impostor, \
                zenoh.open(client_config([clinic.router], tls=clinic.tls("armA"))) as robot:
            heard = _subscribe(screen, "gazetable/*/attention")
            cues = _subscribe(screen, "gazetable/tA/cue")
            _wait("the supervisor hears both", lambda: {"gazetable/tA/attention", "gazetable/tB/attention"} <= set(heard))
            time.sleep(0.5)  # declarations settle
            impostor.put("gazetable/tA/cue", b'{"schema": "gazetable.cue/1"}')
            impostor.put("gazetable/tA/attention", b"{}")
            time.sleep(1.0)
            assert cues == []
            robot.put("gazetable/tA/cue", json.dumps({"schema": "gazetable.cue/1", "t_ns": 1, "who": "robot",
                                                      "target_id": "robot", "cue_id": "c-1"}).encode())
            _wait("the robot's cue", lambda: cues == ["gazetable/tA/cue"])
        with pytest.raises(zenoh.ZError):
            zenoh.open(client_config([clinic.router]))  # no certificate

        # The clinic store down for 10 s mid-session: both tables store on, then catch up.
        clinic.server.stop()
        for out in (out_a, out_b):
            out.wait_for("clinic store unreachable", timeout_s=DEADLINE_S)
        time.sleep(10.0)
        clinic.server.start()
        mark = int(_store(clinic, "tA").execute("SELECT max(rowid) FROM gaze_samples").fetchone()[0])
        _wait("table A caught up after the outage", lambda: int(clinic.sql(
            "SELECT coalesce(max(local_id), 0) FROM gazetable.gaze_samples WHERE table_id = 'tA'")[0][0]) >= mark,
            out=out_a)

        # Table A killed mid-session (replication runs every 0.5 s) and started again.
        a.kill()
        a.wait(10)
        (a, out_a) = _run(clinic.config("tA", child="C2"))
        out_a.wait_for("replicating table tA", timeout_s=DEADLINE_S)
        mark = int(_store(clinic, "tA").execute("SELECT max(rowid) FROM gaze_samples").fetchone()[0])
        _wait("table A replicating its new session", lambda: int(clinic.sql(
            "SELECT coalesce(max(local_id), 0) FROM gazetable.gaze_samples WHERE table_id = 'tA'")[0][0]) > mark,
            out=out_a)
    finally:
        codes = [stop(p, timeout_s=30) for p in (a, b)]
    assert codes == [0, 0], out_a.text()[-3000:] + out_b.text()[-3000:]
    for table in ("tA", "tB"):
        _assert_exactly_once(clinic, table)
    assert clinic.sql("SELECT state FROM gazetable.sessions WHERE table_id = 'tA' ORDER BY local_id") == [
        ("interrupted",), ("finished",)]

    # Second run: the child of table A comes to table B; a child is erased at the clinic.
    (a, out_a), (b, out_b) = _run(clinic.config("tA")), _run(clinic.config("tB", child="C1"))
    sup_cfg = clinic.root / "screen.toml"
    port = free_port()
    sup_cfg.write_text(f'table_id = "screen"\ndata_dir = "{clinic.root / "screen"}"\n[web]\nport = {port}\n'
                       f'[zenoh]\nmode = "client"\nlisten = []\nconnect = ["{clinic.router}"]\n[zenoh.tls]\n'
                       f'ca = "{clinic.certs / "ca.pem"}"\ncert = "{clinic.certs / "screen.pem"}"\n'
                       f'key = "{clinic.certs / "screen.key"}"\n[clinic]\ndsn = "{clinic.server.dsn()}"\n'
                       f'password_file = "{clinic.server.password_file}"\ndashboards = {{ tA = "http://127.0.0.1:1/" }}\n',
                       encoding="utf-8")
    sup = subprocess.Popen([*GAZETABLE, "supervisor", "--config", str(sup_cfg)], stdout=subprocess.DEVNULL,
                           stderr=subprocess.PIPE, text=True, env=child_env())
    out_s = Output(sup)
    try:
        line = out_b.wait_for("child C1: from the clinic store", timeout_s=DEADLINE_S)
        assert "gaze_model table tA" in line
        with _store(clinic, "tA") as sa, _store(clinic, "tB") as sb:
            q = "SELECT value_json FROM child_params p JOIN children c ON c.id = p.child_id WHERE c.code = 'C1' " \
                "AND key = 'gaze_model'"
            cal_a, cal_b = json.loads(sa.execute(q).fetchone()[0]), json.loads(sb.execute(q).fetchone()[0])
        assert cal_b.pop("clinic_origin")["table"] == "tA" and cal_b == cal_a

        erased = subprocess.run([*GAZETABLE, "clinic", "erase", "C2", "--yes", "-c", str(cfg_a)], capture_output=True,
                                text=True, env=child_env(), timeout=DEADLINE_S)
        assert erased.returncode == 0 and "erased child 'C2'" in erased.stdout, erased.stderr

        def gone(table: str) -> bool:
            with _store(clinic, table) as s:
                return s.execute("SELECT count(*) FROM children WHERE code = 'C2'").fetchone()[0] == 0
        _wait("the erasure reached both tables", lambda: gone("tA") and gone("tB"), out=out_a)
        assert clinic.sql("SELECT count(*) FROM gazetable.sessions WHERE child_code = 'C2'") == [(0,)]

        password = re.search(r"one-time password (\S+)", out_s.wait_for("one-time password",
                                                                        timeout_s=DEADLINE_S)).group(1)
        with httpx.Client(base_url=f"http://127.0.0.1:{port}", timeout=30) as web:
            assert web.post("/login", json={"username": "therapist", "password": password}).status_code == 200

            def both_live() -> bool:
                tables = {t["table_id"]: t for t in web.get("/supervisor/tables").json()}
                return {"tA", "tB"} <= set(tables) and all(tables[t]["answering"] for t in ("tA", "tB"))
            _wait("the supervisor lists both tables", both_live, out=out_s)
            tables = {t["table_id"]: t for t in web.get("/supervisor/tables").json()}
            assert tables["tB"]["session"]["child_code"] == "C1" and tables["tA"]["dashboard"] == "http://127.0.0.1:1/"
            page = web.get("/supervisor").text
            assert 'id="tables"' in page and "tA" in page and "tB" in page
            sessions = web.get("/clinic/api/children/C1").json()
            assert {s["table_id"] for s in sessions} == {"tA", "tB"}  # a child's sessions across tables
            assert all(0.0 <= s["shares"]["robot"] <= 1.0 for s in sessions)
            assert 'class="point"' in web.get("/clinic/children/C1").text
            listed = {c["code"]: c for c in web.get("/clinic/api/children").json()}
            assert set(listed["C1"]["tables"]) == {"tA", "tB"} and "C2" not in listed  # C2 was erased
            assert 'href="/clinic/children/C1"' in web.get("/clinic/children").text
            first = sessions[0]
            detail = web.get(f"/clinic/api/sessions/{first['table_id']}/{first['session_id']}").json()
            assert detail["child_code"] == "C1" and detail["counts"]["gaze_samples"] > 0 and "summary" in detail
            assert 'id="episodes"' in web.get(f"/clinic/sessions/{first['table_id']}/{first['session_id']}").text
            assert web.get("/clinic/api/sessions/tA/999999").status_code == 404
    finally:
        codes = [stop(p, timeout_s=30) for p in (a, b, sup)]
    assert codes[:2] == [0, 0], out_a.text()[-3000:] + out_b.text()[-3000:]
    for table in ("tA", "tB"):
        _assert_exactly_once(clinic, table)
    assert clinic.sql("SELECT count(*) FROM gazetable.audit WHERE table_id LIKE 'clinic:supervisor:%%'")[0][0] >= 1


def test_a_refused_certificate_is_logged_with_the_router_and_the_table_runs_on(clinic: Clinic) -> None:
    proc, out = _run(clinic.config("tC", clinic=False), "--seconds", "20")
    line = out.wait_for("not linked", timeout_s=DEADLINE_S)
    assert clinic.router in line and "expired" in line
    assert "zenoh.tls:" in out.text() and "expired on" in out.text()  # its own certificate checked at start
    assert proc.wait(DEADLINE_S) == 0
    with _store(clinic, "tC") as s:
        assert s.execute("SELECT count(*) FROM gaze_samples").fetchone()[0] > 0
