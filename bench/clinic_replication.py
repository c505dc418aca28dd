"""Clinic replication: two tables at 30 Hz replicating every row to a local PostgreSQL.

Each table is a real store (SQLite file, the service's writer thread) fed by the
observation-level twin (``drivers/twin/observation.py``: a noisy GazeRay toward the child's
target, no rendering) at 30 Hz: one gaze sample and one attention estimate per frame, an
episode each time the target changes, the objects once. Each table's :class:`Replicator` (the
one ``gazetable run`` starts from ``[clinic]``) sends to one PostgreSQL server started here
(tests/pgserver.py: Unix socket only, fsync off).

Phases: steady (lag), the server stopped for ``--outage-s`` while the tables go on writing,
then catch-up. ``lag_p95_s``: per gaze sample, the first poll (every 50 ms) of the clinic's
newest ``local_id`` of that table at or past it, minus when the table wrote it, steady phase.
``catch_up_rows_per_s``: per table, the rows arriving at the clinic from its replicator's
reconnection until every row it wrote before the server came back is there (polled every 50 ms
on one connection), per second; the slower table's (the reconnection backoff is printed apart),
against the production rate of both tables together. ``lost_rows`` and ``duplicate_rows``:
every (table, local id) of every replicated table keyed by its row id at the clinic against
each table's SQLite rows, after both stopped. Baseline in the same process on the same
server: the same gaze rows sent one INSERT and one commit per row (naive row-at-a-time
forwarding). Last line: JSON with ``lag_p95_s``, ``catch_up_rows_per_s``, ``lost_rows``,
``duplicate_rows`` (and the ratios).
"""

from __future__ import annotations

import os

os.environ["DEPTHAI_PROTOCOL"] = "usb"
os.environ["DEPTHAI_TELEMETRY"] = "0"

import argparse  # noqa: E402
import json  # noqa: E402
import logging  # noqa: E402
import shutil  # noqa: E402
import sqlite3  # noqa: E402
import sys  # noqa: E402
import tempfile  # noqa: E402
import threading  # noqa: E402
import time  # noqa: E402
from pathlib import Path  # noqa: E402

import numpy as np  # noqa: E402
import psycopg  # noqa: E402

from gazetable.core.rig import default_rig  # noqa: E402
from gazetable.core.types import AttentionEstimate, Episode  # noqa: E402
from gazetable.drivers.twin.observation import ObservationTwin  # noqa: E402
from gazetable.service.clinic import pg, pgschema  # noqa: E402
from gazetable.service.clinic.replicate import Replicator  # noqa: E402
from gazetable.service.clinic.settings import ClinicConfig  # noqa: E402
from gazetable.service.store import Store, open_store  # noqa: E402
from gazetable.service.store.replicated import REPLICATED  # noqa: E402

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))
from tests import pgserver  # noqa: E402

logger = logging.getLogger("bench.clinic_replication")
RATE_HZ = 30.0
POLL_S = 0.05
TARGET_EVERY_S = 2.0
TABLES = ("roomA", "roomB")
BY_ROW_ID = [r.name for r in REPLICATED if not r.key]  # compared pair by pair
STREAMED = ("gaze_samples", "attention", "episodes")  # the rows a running session adds


class Table:
    """One table: its store, its twin child writing at 30 Hz, its replicator."""

    def __init__(self, table_id: str, folder: Path, cfg: ClinicConfig, *, seed: int) -> None:
        self.table_id = table_id
        self.store: Store = open_store(folder / table_id)
        self.session = self.store.start_session(table_id=table_id, child_code=f"C-{table_id}")
        self.replicator = Replicator(self.store, cfg, table_id=table_id, host=f"bench-{table_id}")
        self.twin = ObservationTwin(default_rig(), seed=seed)
        self.objects = self.twin.layout(3)
        self.written_at: list[float] = []  # monotonic time of the k-th gaze sample (row id k + 1)
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._write, name=f"table-{table_id}", daemon=True)
        self.stopped = False

    def start(self) -> None:
        for o in self.objects:
            self.store.upsert_object(self.session, o)
        self.replicator.start()
        self._thread.start()

    def _write(self) -> None:
        period = 1.0 / RATE_HZ
        start = time.monotonic()
        target, since = 0, 0
        for i in range(10**9):
            wake = start + i * period
            while (now := time.monotonic()) < wake:
                if self._stop.wait(wake - now):
                    return
            t_ns = time.monotonic_ns()
            if i and i % int(TARGET_EVERY_S * RATE_HZ) == 0:
                obj = self.objects[target].object_id
                self.store.add_episode(self.session, Episode("fixation", obj, since, t_ns, 0.9, 0.8))
                target, since = (target + 1) % len(self.objects), t_ns
            obj = self.objects[target]
            self.store.add_gaze(self.session, self.twin.gaze_at(np.asarray(obj.centroid_mm), t_ns))
            self.written_at.append(time.monotonic())
            rest = (1.0 - 0.8) / (len(self.objects) - 1)
            post = {o.object_id: (0.8 if o is obj else rest) for o in self.objects}
            self.store.add_attention(self.session, AttentionEstimate(t_ns, post, obj.object_id, 0.8,
                                                                     "oak_child", 0.9))

    def stop(self) -> None:
        self._stop.set()
        self._thread.join(5)
        self.store.end_session(self.session, state="finished", reason="bench")
        self.store.flush()
        self.replicator.stop(final_sync_s=30.0)
        self.store.close()
        self.stopped = True


class Watcher:
    """Polls the clinic's newest gaze ``local_id`` per table every ``POLL_S`` (None while down)."""

    def __init__(self, cfg: ClinicConfig) -> None:
        self.cfg = cfg
        self.polls: list[tuple[float, dict[str, int]]] = []
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name="clinic-watcher", daemon=True)
        self._thread.start()

    def _run(self) -> None:
        conn = None
        while not self._stop.wait(POLL_S):
            try:
                if conn is None or conn.closed:
                    conn = pg.connect(self.cfg, autocommit=True, timeout_s=1.0)
                rows = conn.execute(f"SELECT table_id, max(local_id) FROM {pg.SCHEMA}.gaze_samples "
                                    "GROUP BY table_id").fetchall()
                self.polls.append((time.monotonic(), {t: int(m) for t, m in rows}))
            except Exception:  # noqa: BLE001 - the server is down in the outage phase
                conn = None
        if conn is not None:
            conn.close()

    def stop(self) -> None:
        self._stop.set()
        self._thread.join(5)

    def lags(self, table: Table, *, upto_s: float) -> list[float]:
        """Per gaze sample written before ``upto_s`` (monotonic): when it was first seen minus written."""
        out, j = [], 0
        polls = [(t, p.get(table.table_id, 0)) for t, p in self.polls]
        for k, written in enumerate(list(table.written_at)):
            if written > upto_s:
                break
            while j < len(polls) and polls[j][1] < k + 1:
                j += 1
            if j == len(polls):
                break
            out.append(polls[j][0] - written)
        return out


def _clinic_count(cfg: ClinicConfig, table_id: str) -> int:
    """The streamed rows of one table at the clinic."""
    with pg.connect(cfg, autocommit=True) as c:
        return sum(int(c.execute(f"SELECT count(*) FROM {pg.SCHEMA}.{t} WHERE table_id = %s",
                                 (table_id,)).fetchone()[0]) for t in STREAMED)


def _local_tops(table: Table) -> dict[str, int]:
    with sqlite3.connect(f"file:{table.store.path}?mode=ro", uri=True) as c:
        return {t: int(c.execute(f"SELECT coalesce(max(rowid), 0) FROM {t}").fetchone()[0]) for t in STREAMED}


def _arrived(conn: psycopg.Connection, table: Table, tops: dict[str, int]) -> bool:
    """Every streamed row ``table`` wrote up to ``tops`` is at the clinic (one query)."""
    union = " UNION ALL ".join(f"SELECT coalesce(max(local_id), 0) >= %s FROM {pg.SCHEMA}.{t} WHERE table_id = %s"
                               for t in tops)
    args = [x for t, top in tops.items() for x in (top, table.table_id)]
    return all(r[0] for r in conn.execute(union, args).fetchall())


def compare(cfg: ClinicConfig, table_id: str, db: Path) -> tuple[int, int, int]:
    """(lost, duplicate, unknown) rows of one table, pair by pair over the tables keyed by row id."""
    lost = dup = unknown = 0
    with sqlite3.connect(f"file:{db}?mode=ro", uri=True) as local, pg.connect(cfg, autocommit=True) as c:
        for name in BY_ROW_ID:
            mine = {int(r[0]) for r in local.execute(f"SELECT rowid FROM {name}")}
            theirs = [int(r[0]) for r in c.execute(f"SELECT local_id FROM {pg.SCHEMA}.{name} WHERE table_id = %s",
                                                   (table_id,))]
            lost += len(mine - set(theirs))
            dup += len(theirs) - len(set(theirs))
            unknown += len(set(theirs) - mine)
    return lost, dup, unknown


def naive_rows_per_s(cfg: ClinicConfig, db: Path, *, n: int) -> float:
    """Baseline: ``n`` gaze rows of ``db`` forwarded one INSERT and one commit per row."""
    with sqlite3.connect(f"file:{db}?mode=ro", uri=True) as local:
        rows = local.execute("SELECT rowid, * FROM gaze_samples ORDER BY rowid LIMIT ?", (n,)).fetchall()
    with pg.connect(cfg, autocommit=True) as c:
        c.execute("CREATE TABLE bench_naive AS SELECT * FROM gazetable.gaze_samples WITH NO DATA")
        cols = [r[0] for r in c.execute("SELECT column_name FROM information_schema.columns WHERE "
                                        "table_name = 'bench_naive' ORDER BY ordinal_position")]
        with sqlite3.connect(f"file:{db}?mode=ro", uri=True) as local:
            names = [r[1] for r in local.execute("PRAGMA table_info(gaze_samples)")][1:]
        shared = [x for x in names if x in cols]
        idx = [names.index(x) + 2 for x in shared]  # rowid, id, then the columns
        sql = (f"INSERT INTO bench_naive (table_id, local_id, {', '.join(shared)}) VALUES "
               f"(%s, %s, {', '.join(['%s'] * len(shared))})")
        t0 = time.perf_counter()
        for r in rows:
            with c.transaction():
                c.execute(sql, ("naive", r[0], *[r[i] for i in idx]))
        dt = time.perf_counter() - t0
        c.execute("DROP TABLE bench_naive")
    return len(rows) / dt


def _pcts(values: list[float]) -> dict[str, float]:
    a = np.asarray(values, float)
    return {"p50": float(np.percentile(a, 50)), "p95": float(np.percentile(a, 95)), "max": float(a.max())} \
        if a.size else {"p50": float("nan"), "p95": float("nan"), "max": float("nan")}


def run(*, steady_s: float, outage_s: float, after_s: float, folder: Path) -> dict[str, float]:
    server = pgserver.PgServer()
    tables: list[Table] = []
    try:
        cfg = ClinicConfig(dsn=server.dsn(), password_file=server.password_file)
        with pg.connect(cfg, autocommit=True) as c:
            pgschema.init_clinic(c)
        tables = [Table(t, folder, cfg, seed=i) for i, t in enumerate(TABLES)]
        watcher = Watcher(cfg)
        cpu0, wall0 = time.process_time(), time.monotonic()
        for t in tables:
            t.start()
        time.sleep(steady_s)
        steady_end = time.monotonic()
        cpu_steady = time.process_time() - cpu0

        before = {t.table_id: _clinic_count(cfg, t.table_id) for t in tables}
        server.stop()
        time.sleep(outage_s)
        server.start()
        back = time.monotonic()
        tops = {t.table_id: _local_tops(t) for t in tables}
        linked: dict[str, float] = {}
        caught: dict[str, float] = {}
        with pg.connect(cfg, autocommit=True) as conn:  # one connection: a SCRAM log-in costs the server CPU
            while len(caught) < len(tables):
                now = time.monotonic()
                for t in tables:
                    if t.table_id not in linked and t.replicator.status()["state"] == "replicating":
                        linked[t.table_id] = now
                    if t.table_id in linked and t.table_id not in caught and _arrived(conn, t, tops[t.table_id]):
                        caught[t.table_id] = time.monotonic()
                time.sleep(POLL_S)
        rows = {t.table_id: _clinic_count(cfg, t.table_id) - before[t.table_id] for t in tables}
        rates = {k: rows[k] / max(caught[k] - linked[k], 1e-3) for k in rows}
        time.sleep(after_s)
        for t in tables:
            t.stop()
        watcher.stop()
        wall = time.monotonic() - wall0
        produced_per_s = sum(len(t.written_at) * 2 for t in tables) / wall  # gaze + attention per frame
        lags = [x for t in tables for x in watcher.lags(t, upto_s=steady_end - 1.0)]
        lost = dup = unknown = 0
        for t in tables:
            a, b, c_ = compare(cfg, t.table_id, t.store.path)
            lost, dup, unknown = lost + a, dup + b, unknown + c_
        naive = naive_rows_per_s(cfg, tables[0].store.path, n=1500)
        return {"lag": _pcts(lags), "n_lags": len(lags), "catch_up_rows_per_s": min(rates.values()),
                "catch_up": {k: (rows[k], caught[k] - linked[k], linked[k] - back) for k in rows},
                "production_rows_per_s": produced_per_s,
                "naive_rows_per_s": naive, "lost_rows": lost, "duplicate_rows": dup, "unknown_rows": unknown,
                "cpu_steady_s": cpu_steady, "steady_s": steady_end - wall0,
                "rows": {t.table_id: len(t.written_at) for t in tables}}
    finally:
        for t in tables:
            if not t.stopped:  # an error mid-run
                t.replicator.stop(final_sync_s=0.0)
                t.store.close()
        server.close()


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--quick", action="store_true", help="15 s steady, 10 s outage (under 60 s in all)")
    ap.add_argument("--steady-s", type=float, default=None, help="steady phase (default 60 s)")
    ap.add_argument("--outage-s", type=float, default=None, help="the clinic store down (default 60 s)")
    args = ap.parse_args()
    logging.basicConfig(level=logging.WARNING)
    steady = args.steady_s or (15.0 if args.quick else 60.0)
    outage = args.outage_s or (10.0 if args.quick else 60.0)
    if pgserver.unavailable():
        sys.exit(f"clinic_replication: {pgserver.unavailable()}")
    load0 = os.getloadavg()
    folder = Path(tempfile.mkdtemp(prefix="gazetable-clinic-bench-"))
    try:
        r = run(steady_s=steady, outage_s=outage, after_s=2.0, folder=folder)
    finally:
        shutil.rmtree(folder, ignore_errors=True)
    load1 = os.getloadavg()
    lag = r["lag"]
    print(f"two tables at {RATE_HZ:.0f} Hz (gaze + attention per frame, episodes, objects), replicator poll "
          f"{ClinicConfig.model_fields['poll_s'].default} s; load average {load0[0]:.2f} -> {load1[0]:.2f} "
          f"({os.cpu_count()} cores)")
    print(f"steady {r['steady_s']:.0f} s: lag p50 {lag['p50']:.3f} s, p95 {lag['p95']:.3f} s, max {lag['max']:.3f} s "
          f"over {r['n_lags']} gaze samples (poll {POLL_S * 1000:.0f} ms); process CPU {r['cpu_steady_s']:.1f} s")
    for table, (n, dt, wait) in r["catch_up"].items():
        print(f"outage {outage:.0f} s, {table}: reconnected {wait:.1f} s after the server was back (backoff), then "
              f"{n} rows in {dt:.2f} s = {n / max(dt, 1e-3):.0f} rows/s")
    ratio_prod = r["catch_up_rows_per_s"] / r["production_rows_per_s"]
    ratio_naive = r["catch_up_rows_per_s"] / r["naive_rows_per_s"]
    print(f"production {r['production_rows_per_s']:.0f} rows/s (both tables): catch-up x{ratio_prod:.1f} "
          f"(goal >= 10); baseline one commit per row {r['naive_rows_per_s']:.0f} rows/s: x{ratio_naive:.1f}")
    print(f"pair by pair ({', '.join(BY_ROW_ID)}): lost {r['lost_rows']}, duplicate {r['duplicate_rows']}, "
          f"unknown {r['unknown_rows']}; gaze rows per table {r['rows']}")
    print(json.dumps({"lag_p95_s": round(lag["p95"], 4), "catch_up_rows_per_s": round(r["catch_up_rows_per_s"], 1),
                      "lost_rows": r["lost_rows"], "duplicate_rows": r["duplicate_rows"],
                      "catch_up_vs_production": round(ratio_prod, 2), "catch_up_vs_naive": round(ratio_naive, 2)}))


if __name__ == "__main__":
    main()
