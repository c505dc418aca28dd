"""The robot client against the real daemon, each in its own process, on the live twin.

The daemon runs ``gazetable run --gaze observation`` on the cue_reactive scenario (perception
bypassed: gaze from the twin's true eyes, exact here, so timing is what is tested; everything
after perception is real): the composition root hands each cue from the bus to the twin, whose
scripted child looks at the cued object after the scenario's delay (or, in the ``ignore``
variant, does not). The scenario's three scripted cues are dropped (they would compete with the
robot's) and its length raised so a run never wraps; one small sensor is rendered at 15 fps.
"""

from __future__ import annotations

import csv
import json
import os
import signal
import sqlite3
import subprocess
import sys
import threading
import time
import wave
from importlib import resources
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import zenoh

from gazetable.core.rig import default_rig
from gazetable.robot.bus import robot_config
from tests.integration.bus_helpers import free_port

FPS = 15.0
SENSOR = "oak_child"
TABLE = "robotit"
TARGETS = ("red_box", "yellow_cup", "blue_ball")
LEVELS = ("verbal", "colour_and_side", "eye_contact_first")
ENV = dict(os.environ, DEPTHAI_PROTOCOL="usb", DEPTHAI_TELEMETRY="0")


def _scenario(tmp: Path, mode: str) -> Path:
    """cue_reactive without its scripted cues, 120 s long, at FPS, reacting or ignoring cues."""
    text = (resources.files("gazetable.drivers.twin") / "scenarios" / "cue_reactive.toml").read_text(encoding="utf-8")
    text = text[:text.index("[[events]]")]
    assert "duration_s = 30.0" in text and "fps = 30.0" in text and 'mode = "react"' in text
    text = text.replace("duration_s = 30.0", "duration_s = 120.0").replace("fps = 30.0", f"fps = {FPS}")
    p = tmp / f"cue_{mode}.toml"
    p.write_text(text.replace('mode = "react"', f'mode = "{mode}"'), encoding="utf-8")
    return p


def _trials(tmp: Path, targets: tuple[str, ...]) -> Path:
    p = tmp / "trials.toml"
    lines = ['[settings]', 'timeout_s = 2.0', 'eye_contact_timeout_s = 1.0', 'pause_s = 1.5',
             'praise = ["Well done!", "Great looking!"]', 'look_at_me = "Look at me."',
             '[[levels]]', 'name = "verbal"', 'prompt = "Can you look at the {label}?"',
             '[[levels]]', 'name = "colour_and_side"', 'prompt = "Look at the {colour} one, on your {side}."',
             '[[levels]]', 'name = "eye_contact_first"', 'eye_contact_first = true',
             'prompt = "Now look at the {label}, over there."']
    lines += [f'[[cues]]\ntarget = "{t}"' for t in targets]
    p.write_text("\n".join(lines) + "\n", encoding="utf-8")
    return p


def _start_daemon(tmp: Path, scenario: Path, endpoint: str) -> subprocess.Popen[str]:
    cfg = tmp / "cfg.toml"
    cfg.write_text(f'table_id = "{TABLE}"\ndata_dir = "{tmp / "data"}"\n[zenoh]\nlisten = ["{endpoint}"]\n'
                   f'[[devices]]\nkind = "twin"\nname = "twin"\nscenario = "{scenario}"\nloop = false\n'
                   f'[[devices.streams]]\nsensor_id = "{SENSOR}"\nrole = "child_depth"\nwidth = 640\nheight = 400\n'
                   f'fps = {FPS}\n', encoding="utf-8")
    return subprocess.Popen([sys.executable, "-m", "gazetable", "run", "--config", str(cfg), "--seconds", "90",
                             "--gaze", "observation", "--gaze-noise", "0", "--no-web"],
                            stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True, env=ENV)


class Client:
    """``gazetable robot`` in its own process; stderr read by a thread so "is up" can be awaited."""

    def __init__(self, tmp: Path, trials: Path, connect: list[str], *, env: dict[str, str]) -> None:
        cmd = [sys.executable, "-m", "gazetable", "robot", "--table", TABLE, "--trials", str(trials),
               "--speech", "espeak", "--wav-dir", str(tmp / "wav"), "--log-csv", str(tmp / "log.csv"),
               "--wait-s", "60"]
        for ep in connect:
            cmd += ["--connect", ep]
        (tmp / "wav").mkdir()
        self.proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=env)
        self.err: list[str] = []
        self.up = threading.Event()
        self.waiting = threading.Event()
        self._reader = threading.Thread(target=self._read, daemon=True)
        self._reader.start()

    def _read(self) -> None:
        assert self.proc.stderr is not None
        for line in self.proc.stderr:
            self.err.append(line)
            if "is up" in line:
                self.up.set()
            if "waiting up to" in line:
                self.waiting.set()

    def finish(self, timeout_s: float = 90.0) -> str:
        assert self.proc.stdout is not None
        out = self.proc.stdout.read()
        self.proc.wait(timeout=timeout_s)
        self._reader.join(timeout=5)
        return out


def _stop(proc: subprocess.Popen[str]) -> str:
    if proc.poll() is None:
        proc.send_signal(signal.SIGINT)
    try:
        return proc.communicate(timeout=20)[1]
    except subprocess.TimeoutExpired:
        proc.kill()
        return proc.communicate()[1]


def _db(tmp: Path) -> dict[str, list[tuple[Any, ...]]]:
    with sqlite3.connect(tmp / "data" / "gazetable.db") as db:
        return {"markers": db.execute("SELECT kind, note, target_id, source FROM markers ORDER BY t_ns").fetchall(),
                "cues": db.execute("SELECT who, target_id, cue_id FROM cues ORDER BY t_ns").fetchall(),
                "cues_t": db.execute("SELECT t_ns, target_id, cue_id FROM cues ORDER BY t_ns").fetchall(),
                # FrameSets the daemon processed (rows without a time carry t_ns 0)
                "frames": [t for (t,) in db.execute("SELECT t_ns FROM attention WHERE t_ns > 0 ORDER BY t_ns")],
                # ... and those with a usable gaze: a blink's FrameSet has none (confidence 0)
                "gazed": [t for (t,) in db.execute("SELECT t_ns FROM attention WHERE t_ns > 0 "
                                                   "AND gaze_confidence > 0 ORDER BY t_ns")],
                "joint": db.execute("SELECT target, cue_id, latency_s, success FROM episodes "
                                    "WHERE kind = 'joint_attention' ORDER BY start_ns").fetchall()}


def _log(tmp: Path) -> list[dict[str, str]]:
    with open(tmp / "log.csv", newline="", encoding="utf-8") as f:
        return list(csv.DictReader(f))


def _kill(*procs: subprocess.Popen[str] | None) -> None:
    for p in procs:
        if p is not None and p.poll() is None:
            p.kill()
            p.wait(timeout=10)


@pytest.fixture(scope="module")
def react_run(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Any]:
    """The client starts first (no daemon yet), the daemon 3 s later; three reacting trials."""
    tmp = tmp_path_factory.mktemp("robot_react")
    ep = f"tcp/127.0.0.1:{free_port()}"
    client = Client(tmp, _trials(tmp, TARGETS), [ep], env=ENV)
    daemon = None
    try:
        waiting = client.waiting.wait(30) and client.proc.poll() is None and not client.up.is_set()
        time.sleep(1.0)
        daemon = _start_daemon(tmp, _scenario(tmp, "react"), ep)
        out = client.finish()
        daemon_err = _stop(daemon)
    finally:
        _kill(client.proc, daemon)
    return {"tmp": tmp, "out": out, "err": "".join(client.err), "rc": client.proc.returncode, "waiting": waiting,
            "daemon_err": daemon_err, "db": _db(tmp), "log": _log(tmp)}


MALFORMED = [b"not json", b"[1, 2]", json.dumps({"schema": "gazetable.nope/1"}).encode(),
             json.dumps({"schema": "gazetable.episode/1", "kind": "joint_attention"}).encode()]


@pytest.fixture(scope="module")
def ignore_run(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Any]:
    """The child ignores cues; no espeak-ng on PATH; a second peer sends the client malformed episodes."""
    tmp = tmp_path_factory.mktemp("robot_ignore")
    ep, ep_bad = f"tcp/127.0.0.1:{free_port()}", f"tcp/127.0.0.1:{free_port()}"
    (tmp / "nobin").mkdir()
    daemon = _start_daemon(tmp, _scenario(tmp, "ignore"), ep)
    client = None
    try:
        with zenoh.open(robot_config(mode="peer", connect=[], listen=[ep_bad])) as z:
            client = Client(tmp, _trials(tmp, ("red_box",)), [ep, ep_bad], env=dict(ENV, PATH=str(tmp / "nobin")))
            assert client.up.wait(60), "".join(client.err)
            time.sleep(1.0)  # the client's subscriptions reach this peer
            for payload in MALFORMED:
                z.put(f"gazetable/{TABLE}/episodes", payload)
            out = client.finish()
        daemon_err = _stop(daemon)
    finally:
        _kill(daemon, client.proc if client is not None else None)
    return {"tmp": tmp, "out": out, "err": "".join(client.err), "rc": client.proc.returncode,
            "daemon_err": daemon_err, "db": _db(tmp), "log": _log(tmp)}


def _truth_latency_s(target: str, scenario: Path) -> float:
    """Cue to the first instant the twin's child looks at ``target`` (from rest on the robot),
    plus the sensor's capture-to-host latency that the twin adds to every Frame.t_ns."""
    from gazetable.drivers.twin.timeline import Timeline
    from gazetable.drivers.twin.world import TwinWorld

    rig = default_rig()
    world = TwinWorld(scenario, rig=rig, sensor_ids=[SENSOR])
    try:
        tl = Timeline(world.scenario, rig=rig, head=world.renderer.head, looks=world.renderer.looks, seed=0)
        t_cue = 50.0  # mid-way through a look at the robot, as between the client's trials
        tl.add_cue(t_cue, who="robot", target=target)
        ts = t_cue + np.arange(0.0, 2.0, 0.001)
        first = next(t for t in ts if tl.at(float(t)).looked_at == target)
        return float(first - t_cue) + world.latency_ns[SENSOR] / 1e9
    finally:
        world.close()


def test_client_waits_for_the_daemon_then_runs_every_trial(react_run):
    assert react_run["waiting"], "the client should still be waiting while no daemon runs"
    assert react_run["rc"] == 0, react_run["err"]
    assert "is up" in react_run["err"]
    assert f"{len(TARGETS)}/{len(TARGETS)} trials succeeded" in react_run["out"]


def _said(err: str) -> list[str]:
    return [ln.split("saying: ", 1)[1].rstrip("\n") for ln in err.splitlines() if "saying: " in ln]


def _in_order(needles: list[str], hay: list[str]) -> bool:
    it = iter(hay)
    return all(any(n == h for h in it) for n in needles)


def test_wavs_exist_and_are_speech(react_run):
    wavs = sorted((react_run["tmp"] / "wav").glob("*.wav"))
    said = _said(react_run["err"])
    assert len(wavs) == len(said)  # one WAV per sentence: the trials' and the captions between them
    trial_words = []
    for t, praise in zip(TARGETS, ["Well done!", "Great looking!", "Well done!"]):
        trial_words += [f"Can you look at the {t.replace('_', ' ')}?", praise]
    assert _in_order(trial_words, said), said
    for p in wavs:
        with wave.open(str(p)) as w:
            samples = np.frombuffer(w.readframes(w.getnframes()), dtype=np.int16).astype(np.float64)
            assert w.getnframes() / w.getframerate() > 0.3, p
        assert np.sqrt(np.mean(samples ** 2)) > 300, f"{p} is (nearly) silent"


def test_trial_log_matches_the_scenarios_truth_within_one_frame(react_run, tmp_path):
    log = react_run["log"]
    assert [r["cue_target"] for r in log] == list(TARGETS)
    assert all(r["success"] == "1" and r["level_reached"] == "1" and r["prompts"] == "1" for r in log)
    scenario = _scenario(tmp_path, "react")
    db = react_run["db"]
    frames = np.array(db["frames"], dtype=np.int64)  # the FrameSets the daemon processed
    gazed = np.array(db["gazed"], dtype=np.int64)  # those with a gaze: a fixation can only start on one
    cue_t = {c: t for t, _, c in db["cues_t"]}
    for r, (_, cue_id, _, _) in zip(log, db["joint"]):
        truth = _truth_latency_s(r["cue_target"], scenario)
        # One frame period, or the real gap between frames with a gaze at the truth instant: a
        # loaded machine can make the realtime twin skip a frame, and the scripted blinks (at
        # scene times, so at any phase of a cue the client times) leave frames without a gaze.
        at = cue_t[cue_id] + int(truth * 1e9)
        i = int(np.searchsorted(gazed, at))
        gap_s = (gazed[min(i, len(gazed) - 1)] - gazed[max(i - 1, 0)]) / 1e9
        assert abs(float(r["latency_s"]) - truth) <= max(1.0 / FPS, gap_s) + 1e-3, (r, truth, gap_s)
    span_s = (frames[-1] - frames[0]) / 1e9
    assert len(frames) >= 0.8 * span_s * FPS  # the twin kept (nearly) its frame rate (blinks have no gaze)
    joint = db["joint"]  # the store has the same joint-attention episodes
    # the CSV keeps 4 decimals: equal to the stored latency within its own rounding (no double rounding)
    assert [(t, s) for t, _, _, s in joint] == [(r["cue_target"], 1) for r in log]
    assert all(abs(lat - float(r["latency_s"])) <= 0.5e-4 + 1e-12 for (_, _, lat, _), r in zip(joint, log)), \
        (joint, log)


def test_markers_and_cues_arrive_in_the_store(react_run):
    db = react_run["db"]
    expected = []
    for t in TARGETS:
        expected += [("trial_start", t), ("prompt", t), ("reward", t), ("trial_end", t)]
    assert [(k, tid) for k, _, tid, _ in db["markers"]] == expected
    assert {src for *_, src in db["markers"]} == {"bus"}
    assert [tid for _, tid, _ in db["cues"]] == list(TARGETS)
    assert [c for _, c, _, _ in db["joint"]] == [c for *_, c in db["cues"]]


def test_ignored_cues_step_through_every_help_level(ignore_run):
    assert ignore_run["rc"] == 0, ignore_run["err"]
    (row,) = ignore_run["log"]
    assert (row["success"], row["level_reached"], row["level_name"], row["prompts"], row["latency_s"]) == \
        ("0", "3", "eye_contact_first", "3", "")
    db = ignore_run["db"]
    assert [(k, n) for k, n, _, _ in db["markers"]] == \
        [("trial_start", "trial 1")] + [("prompt", lv) for lv in LEVELS] + [("trial_end", "failure")]
    assert len({c for *_, c in db["cues"]}) == 3
    assert all(s == 0 for *_, s in db["joint"])  # whatever expired before the stop failed
    printed = [ln.removeprefix("robot says: ") for ln in ignore_run["out"].splitlines() if ln.startswith("robot says: ")]
    assert printed == _said(ignore_run["err"])  # the print fallback printed every sentence
    assert _in_order(["Can you look at the red box?", "Look at the red one, on your right.", "Look at me.",
                      "Now look at the red box, over there."], printed), printed


def test_without_espeak_it_prints_with_one_warning(ignore_run):
    assert ignore_run["err"].count("espeak-ng not found") == 1
    assert not list((ignore_run["tmp"] / "wav").glob("*.wav"))


def test_malformed_messages_are_counted_and_ignored(ignore_run):
    assert f"ignored {len(MALFORMED)} malformed messages" in ignore_run["out"]
    assert ignore_run["log"][0]["level_reached"] == "3"  # the trial ran on regardless


def test_sigterm_while_waiting_for_the_daemon_exits_cleanly(tmp_path):
    client = Client(tmp_path, _trials(tmp_path, ("red_box",)), [f"tcp/127.0.0.1:{free_port()}"], env=ENV)
    try:
        assert client.waiting.wait(30), "".join(client.err)
        time.sleep(0.5)
        assert client.proc.poll() is None  # still waiting: no daemon
        client.proc.send_signal(signal.SIGTERM)
        client.finish(timeout_s=15)
    finally:
        _kill(client.proc)
    assert client.proc.returncode == 130, "".join(client.err)
    assert "interrupted" in "".join(client.err) and "Traceback" not in "".join(client.err)
    assert not (tmp_path / "log.csv").exists()  # no trial ran


def test_bad_mode_and_bad_script_are_one_line_errors(tmp_path):
    bad = tmp_path / "bad.toml"
    bad.write_text('[[cues]]\ntarget = "red_box"\n[[levels]]\nprompt = "Look at {thing}"\n', encoding="utf-8")
    for args, needle in ((["--mode", "router"], "--mode: 'router' is not peer or client"),
                         (["--trials", str(bad)], "levels[0].prompt: unknown placeholder")):
        proc = subprocess.run([sys.executable, "-m", "gazetable", "robot", *args], capture_output=True, text=True,
                              env=ENV, timeout=60)
        assert proc.returncode == 2 and needle in proc.stderr and "Traceback" not in proc.stderr, proc.stderr


def test_daemon_refuses_a_bad_gaze_source(tmp_path):
    cfg = tmp_path / "cfg.toml"
    cfg.write_text(f'data_dir = "{tmp_path / "data"}"\n[zenoh]\nlisten = ["tcp/127.0.0.1:{free_port()}"]\n',
                   encoding="utf-8")
    proc = subprocess.run([sys.executable, "-m", "gazetable", "run", "--config", str(cfg), "--gaze", "oracle",
                           "--no-web", "--seconds", "1"], capture_output=True, text=True, env=ENV, timeout=60)
    assert proc.returncode == 2 and "--gaze: 'oracle' is not perception or observation" in proc.stderr, proc.stderr
