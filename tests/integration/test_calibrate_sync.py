"""``gazetable calibrate sync`` on the twin: an emulated event box on a socat pty pair (its own
clock seconds off the host's, drifting, 1-3 ms per reply) flashes the twin's LED on command; the
twin's sensors lag by per-seed latencies (webcams 20-120 ms, depth units 30-80 ms). The command
recovers them within a quarter frame period and writes them into the rig; the daemon that
`gazetable run` builds then stamps every frame with its exposure time, and GET /doctor on the
running service says so. (The FrameSet skew against truth before and after: bench/sync_latency.py
and the synchronizer's unit tests.) Bad input: a box that never answers, flashes no camera sees."""

from __future__ import annotations

import dataclasses
import json
import shutil
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from gazetable.core.rig import default_rig, load_rig, save_rig

# the twin renders live: on a starved machine the measurement takes minutes, not the default 300 s
pytestmark = [pytest.mark.skipif(shutil.which("socat") is None, reason="socat not installed (deploy/apt-packages.txt)"),
              pytest.mark.timeout(900)]

SEED = 5
FPS = 30.0


def small_rig(path: Path) -> Path:
    """The default rig with smaller images (same views): the twin renders it ~3x faster."""
    rig = default_rig()
    sensors = {k: dataclasses.replace(v, camera=v.camera.scaled(480, 270) if v.role == "face_cam"
                                      else v.camera.scaled(320, 200)) for k, v in rig.sensors.items()}
    save_rig(dataclasses.replace(rig, sensors=sensors), path)
    return path


def write_config(folder: Path, *, eventbox: str = "twin", seed: int = SEED) -> Path:
    """A twin table config in ``folder`` (its rig beside it, its data directory with the user's model)."""
    from gazetable.core.models import FACE_LANDMARKER, default_data_dir, model_path

    (folder / "data" / "models").mkdir(parents=True, exist_ok=True)
    model = model_path(data_dir=default_data_dir())
    if model.exists() and not (folder / "data" / "models" / FACE_LANDMARKER.filename).exists():
        (folder / "data" / "models" / FACE_LANDMARKER.filename).symlink_to(model)
    if not (folder / "rig.toml").exists():
        small_rig(folder / "rig.toml")
    cfg = folder / "config.toml"
    cfg.write_text(f'data_dir = "data"\nrig = "rig.toml"\n[[devices]]\nkind = "twin"\nname = "twin"\n'
                   f'scenario = "led_sync"\nseed = {seed}\n[eventbox]\nurl = "{eventbox}"\n')
    return cfg


def run_sync(cfg: Path, *args: str, timeout_s: float = 600.0) -> subprocess.CompletedProcess[str]:
    return subprocess.run([sys.executable, "-m", "gazetable", "calibrate", "sync", "--config", str(cfg), *args],
                          capture_output=True, text=True, timeout=timeout_s, check=False)


def truth_latencies_ns(rig_path: Path) -> dict[str, int]:
    from gazetable.drivers.twin.scenario import load_scenario
    from gazetable.drivers.twin.world import sensor_latencies_ns

    rig = load_rig(rig_path)
    return sensor_latencies_ns(load_scenario("led_sync", rig=rig), rig, list(rig.sensors), seed=SEED)


@pytest.fixture(scope="module")
def synced(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, dict]:
    cfg = write_config(tmp_path_factory.mktemp("sync"))
    p = run_sync(cfg, "--flashes", "6", "--json")
    assert p.returncode == 0, p.stdout + p.stderr
    assert "Traceback" not in p.stderr
    return cfg, json.loads(p.stdout.strip().splitlines()[-1])


def test_recovers_the_drawn_latencies_within_a_quarter_frame(synced: tuple[Path, dict]) -> None:
    cfg, result = synced
    rig = load_rig(cfg.parent / "rig.toml")
    truth = truth_latencies_ns(cfg.parent / "rig.toml")
    assert len(set(truth.values())) == 5 and max(truth.values()) - min(truth.values()) > 1e9 / FPS  # > a frame apart
    for sid, spec in rig.sensors.items():
        lat = spec.latency
        assert lat is not None, sid
        err_ms = (lat.offset_ns - truth[sid]) / 1e6
        print(f"{sid}: measured {lat.offset_ns / 1e6:.2f} ms, true {truth[sid] / 1e6:.2f} ms, error {err_ms:+.2f}")
        assert abs(err_ms) < 1000.0 / FPS / 4, (sid, err_ms)
        assert lat.flashes >= 3 and 0 <= lat.spread_ns < 15e6 and lat.date == time.strftime("%Y-%m-%d", time.gmtime())
        assert result["sensors"][sid]["problem"] == ""
    clock = result["clock"]
    assert clock["offset_s"] != 0 and clock["jitter_ms"] > 0 and clock["pings"] >= 20


def test_the_service_daemon_applies_them(synced: tuple[Path, dict]) -> None:
    """make_daemon (what `gazetable run` builds) subtracts the rig's latencies from every stamp: in its
    FrameSets, stamp minus the twin's scene clock is then one constant for every sensor (raw, it is
    that constant plus each sensor's own latency, which span more than a frame)."""
    from gazetable.cli.compose import make_daemon, pipeline_for
    from gazetable.service.config import load_config

    cfg, _ = synced
    config = load_config(cfg)
    rig = config.load_rig()
    daemon = make_daemon(config, open_db=False, spec=pipeline_for(store=None, gc_freeze=False))
    assert daemon.synchronizer.offsets_ns == rig.latency_offsets_ns() and len(rig.latency_offsets_ns()) == 5
    lead_ms: list[dict[str, float]] = []

    def on_frameset(ctx) -> None:  # noqa: ANN001
        lead_ms.append({sid: (f.t_ns - f.device_t_ns) / 1e6 for sid, f in ctx.frameset.frames.items()})
    daemon.on_frameset = on_frameset
    daemon.start()
    try:
        deadline = time.monotonic() + 90.0
        while len(lead_ms) < 20 and time.monotonic() < deadline:
            time.sleep(0.1)
    finally:
        daemon.stop()
    assert len(lead_ms) >= 20, len(lead_ms)
    truth = truth_latencies_ns(cfg.parent / "rig.toml")
    per_sensor = {sid: float(np.median([d[sid] for d in lead_ms if sid in d])) for sid in truth
                  if any(sid in d for d in lead_ms)}
    spread = max(per_sensor.values()) - min(per_sensor.values())
    print(f"stamp - scene time across sensors: spread {spread:.2f} ms corrected; raw latencies span "
          f"{(max(truth.values()) - min(truth.values())) / 1e6:.1f} ms")
    assert sorted(per_sensor) == sorted(truth) and spread < 1000.0 / FPS / 4


def test_get_doctor_on_the_running_service_for_admins_only(synced: tuple[Path, dict]) -> None:
    """`gazetable run` on the measured rig: GET /doctor (an admin logged in) reports the latencies applied to
    every frame, the emulated box's heartbeat and each sensor's frames; without a login, or for a
    therapist, it is refused."""
    import httpx

    from gazetable.cli.web_cmd import USERS_DB
    from gazetable.web.users import UserDB
    from tests.procs import free_port, read_until, running, stop

    cfg, _ = synced
    served = cfg.parent / "served.toml"
    port = free_port()
    served.write_text(cfg.read_text() + f'[web]\nport = {port}\n[zenoh]\nlisten = ["tcp/127.0.0.1:{free_port()}"]\n')
    users = UserDB(cfg.parent / "data" / USERS_DB)
    users.add("doc", "doctor-password-1", role="admin")
    users.add("ther", "therapist-password-1")
    users.close()
    with running([sys.executable, "-m", "gazetable", "run", "--config", str(served), "--no-analysis", "--seconds", "90"],
                 stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True) as proc:
        read_until(proc, "dashboard and API at", stream="stdout", timeout_s=60, keep_draining=True)
        with httpx.Client(base_url=f"http://127.0.0.1:{port}", timeout=30.0) as c:
            assert c.get("/doctor").status_code in (401, 303)
            assert c.post("/login", json={"username": "ther", "password": "therapist-password-1"}).status_code == 200
            assert c.get("/doctor").status_code == 403  # admins only
            c.cookies.clear()
            assert c.post("/login", json={"username": "doc", "password": "doctor-password-1"}).status_code == 200
            deadline = time.monotonic() + 60.0
            while True:  # until every sensor has been sampled (the twin renders slowly here)
                r = c.get("/doctor")
                assert r.status_code == 200, r.text
                report = r.json()
                if not any(row["check"] == "frames" for row in report["rows"]) or time.monotonic() > deadline:
                    break
                time.sleep(1.0)
        assert stop(proc, timeout_s=20) == 0
    by = {(row["check"], row["subject"]): row for row in report["rows"]}
    lat = by[("latencies", "rig")]
    assert lat["status"] == "pass" and "applied to every frame" in lat["detail"], lat
    assert by[("event box", next(s for c, s in by if c == "event box"))]["status"] == "pass"
    for sid in ("face_left", "oak_table"):
        assert by[("size", sid)]["status"] == "pass" and ("exposure", sid) in by, sid
    assert by[("depth", "oak_table")]["status"] == "pass"
    assert by[("zenoh listen", next(s for c, s in by if c == "zenoh listen"))]["detail"].startswith("this service")
    # without the perception stages (--no-analysis) no face is looked for: those rows say so
    assert {row["check"] for row in report["rows"] if row["status"] == "fail"} <= {"face"}


def test_a_box_that_never_answers_writes_nothing(tmp_path: Path) -> None:
    a, b = tmp_path / "host", tmp_path / "nobody"
    socat = subprocess.Popen(["socat", f"pty,raw,echo=0,link={a}", f"pty,raw,echo=0,link={b}"],
                             stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    try:
        deadline = time.monotonic() + 5
        while not a.exists() and time.monotonic() < deadline:
            time.sleep(0.01)
        cfg = write_config(tmp_path / "cfg", eventbox=str(a))
        before = (cfg.parent / "rig.toml").read_bytes()
        p = run_sync(cfg, "--flashes", "3")
        out = " ".join((p.stdout + p.stderr).split())
        assert p.returncode == 2 and "Traceback" not in out, out
        assert "no $HB answer to $PING" in out and "What to do" in out
        assert (cfg.parent / "rig.toml").read_bytes() == before
    finally:
        socat.terminate()
        socat.wait(5)


def test_flashes_no_camera_sees_are_a_row_each_and_nothing_is_written(tmp_path: Path) -> None:
    cfg = write_config(tmp_path)
    before = (tmp_path / "rig.toml").read_bytes()
    p = run_sync(cfg, "--flashes", "3", "--min-rise", "250", "--json")  # no lit pixel rises that far
    assert p.returncode == 1, p.stdout + p.stderr
    result = json.loads(p.stdout.strip().splitlines()[-1])
    assert not result["ok"] and set(result["sensors"]) == set(default_rig().sensors)
    for sid, row in result["sensors"].items():
        assert "never saw the LED" in row["problem"] or "not located" in row["problem"], (sid, row)
    assert "nothing written" in p.stderr
    assert (tmp_path / "rig.toml").read_bytes() == before
