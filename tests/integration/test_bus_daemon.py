"""`gazetable run` on the twin with the bus: listeners in other processes receive its messages,
its queryables answer, and its liveliness token goes away when it stops."""

from __future__ import annotations

import json
import os
import signal
import socket
import subprocess
import sys
import threading
import time
import warnings
from typing import Any

import jsonschema
import pytest
import zenoh

from gazetable.core.models import model_path
from gazetable.service.bus import client_config
from gazetable.service.bus.schemas import load_schema
from tests.integration.bus_helpers import collect_lines, free_port, start_listener
from tests.procs import communicate_or_diagnose

MAX_RUN_S = 120.0
WAIT_S = 45.0  # at most this long for all sensors' health, 10 attention, 1 episode
STEMS = {"gaze": "gaze", "attention": "attention", "episodes": "episode", "objects": "objects",
         "health": "health"}
SENSORS = {"face_right", "face_centre", "face_left", "oak_child", "oak_table"}


def _wait_port(port: int, timeout_s: float, proc: subprocess.Popen[str]) -> bool:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline and proc.poll() is None:
        with socket.socket() as s:
            if s.connect_ex(("127.0.0.1", port)) == 0:
                return True
        time.sleep(0.2)
    return False


def _stop(proc: subprocess.Popen[str]) -> tuple[str, str]:
    if proc.poll() is None:
        proc.send_signal(signal.SIGINT)
    try:
        return proc.communicate(timeout=15)
    except subprocess.TimeoutExpired:
        proc.kill()
        return proc.communicate()
    except ValueError:  # stdout is being read by a collector thread
        proc.wait(timeout=15)
        return "", ""


@pytest.fixture(scope="module")
def daemon_run(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Any]:
    tmp = tmp_path_factory.mktemp("daemon")
    model = model_path()
    if not model.is_file():
        pytest.skip(f"face model {model} not installed (run `gazetable models fetch`)")
    (tmp / "data").mkdir()
    (tmp / "data" / "models").symlink_to(model.parent, target_is_directory=True)
    port, web_port = free_port(), free_port()
    ep = f"tcp/127.0.0.1:{port}"
    cfg = tmp / "cfg.toml"
    cfg.write_text(f'table_id = "twinbus"\ndata_dir = "{tmp / "data"}"\n[zenoh]\n'
                   f'listen = ["{ep}"]\n[web]\nport = {web_port}\n')
    env = dict(os.environ, DEPTHAI_PROTOCOL="usb", DEPTHAI_TELEMETRY="0")
    daemon = subprocess.Popen([sys.executable, "-m", "gazetable", "run", "--config", str(cfg),
                               "--seconds", str(MAX_RUN_S)], stdout=subprocess.DEVNULL,
                              stderr=subprocess.PIPE, text=True, env=env)
    try:
        if not _wait_port(port, 90, daemon):
            _, err = _stop(daemon)
            pytest.fail(f"daemon never listened on {ep}: {err[-2000:]}")
        data = start_listener("gazetable/twinbus/**", ep, count=0, timeout_s=MAX_RUN_S)
        alive = start_listener("gazetable/twinbus/alive", ep, count=0, timeout_s=MAX_RUN_S,
                               liveliness=True)
        lines: list[dict[str, Any]] = []
        alive_lines: list[dict[str, Any]] = []
        readers = [threading.Thread(target=collect_lines, args=(data, lines), daemon=True),
                   threading.Thread(target=collect_lines, args=(alive, alive_lines), daemon=True)]
        for t in readers:
            t.start()

        def enough() -> bool:
            keys = [ln["key"] for ln in lines]
            sensors = {k.rsplit("/", 1)[1] for k in keys if "/health/" in k}
            n_att = sum(k.endswith("/attention") for k in keys)
            n_ep = sum(k.endswith("/episodes") for k in keys)
            return sensors == SENSORS and n_att >= 10 and n_ep >= 1

        deadline = time.monotonic() + WAIT_S
        while not enough() and time.monotonic() < deadline and daemon.poll() is None:
            time.sleep(0.2)
        with zenoh.open(client_config([ep], mode="peer")) as s:
            state = [json.loads(r.ok.payload.to_bytes())
                     for r in s.get("gazetable/twinbus/state", timeout=5.0) if r.ok is not None]
            session = [json.loads(r.ok.payload.to_bytes())
                       for r in s.get("gazetable/twinbus/session", timeout=5.0) if r.ok is not None]
        daemon.send_signal(signal.SIGTERM)
        _, derr = communicate_or_diagnose(daemon, timeout_s=60, what="gazetable run after SIGTERM")
        time.sleep(1.5)  # let the token's deletion reach the liveliness listener
        _stop(data)
        _stop(alive)
        for t in readers:
            t.join(timeout=10)
    finally:
        if daemon.poll() is None:
            daemon.kill()
    return {"lines": lines, "alive": alive_lines,
            "state": state, "session": session, "daemon_rc": daemon.returncode,
            "daemon_log": derr}


def test_messages_reach_other_process_and_validate(daemon_run: dict[str, Any]) -> None:
    assert daemon_run["daemon_rc"] == 0, daemon_run["daemon_log"][-6000:]
    if "exit_guard" in daemon_run["daemon_log"]:  # every step done, a library's teardown stalled: on record
        warnings.warn("gazetable run: the exit guard ended a stalled teardown:\n" + daemon_run["daemon_log"][-6000:],
                      stacklevel=1)
    lines = daemon_run["lines"]
    keys = {ln["key"].split("/", 2)[2].split("/")[0] for ln in lines}
    assert {"health", "objects"} <= keys
    health_sensors = {ln["key"].rsplit("/", 1)[1] for ln in lines if "/health/" in ln["key"]}
    assert health_sensors == SENSORS
    for ln in lines:
        jsonschema.validate(ln["payload"], load_schema(STEMS[ln["key"].split("/")[2]]))


def test_queryables_answer(daemon_run: dict[str, Any]) -> None:
    assert len(daemon_run["state"]) == 1 and len(daemon_run["session"]) == 1
    jsonschema.validate(daemon_run["state"][0], load_schema("state"))
    jsonschema.validate(daemon_run["session"][0], load_schema("session"))
    assert set(daemon_run["state"][0]["health"]) == SENSORS
    assert daemon_run["session"][0]["table_id"] == "twinbus"


def test_liveliness_token_goes_away_when_daemon_stops(daemon_run: dict[str, Any]) -> None:
    kinds = [(a["key"], a["kind"]) for a in daemon_run["alive"]]
    assert kinds == [("gazetable/twinbus/alive", "put"), ("gazetable/twinbus/alive", "delete")]


def test_attention_and_episodes_published(daemon_run: dict[str, Any]) -> None:
    log = daemon_run["daemon_log"]
    stages = next((ln for ln in log.splitlines() if "daemon running" in ln), "")
    if "attention" not in stages:
        pytest.skip(f"the daemon wires no attention stage yet ({stages.split('stages')[-1]})")
    keys = [ln["key"].split("/")[2] for ln in daemon_run["lines"]]
    counts = {k: keys.count(k) for k in set(keys)}
    assert counts.get("attention", 0) >= 10 and counts.get("episodes", 0) >= 1, counts
