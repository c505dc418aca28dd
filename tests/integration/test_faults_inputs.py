"""Floods of malformed input: 10k serial lines into the event box, and 10k malformed Zenoh inputs
plus 10k bad serial lines into a running ``gazetable run`` process.

The bus-level count of 10k malformed Zenoh inputs is in
tests/integration/test_bus_zenoh.py::test_ten_thousand_malformed_inputs_are_counted (not
repeated here); this file adds the event box's exact counts over a real pty and the whole
daemon process taking both floods: no crash, the valid inputs among them all stored.
"""

from __future__ import annotations

import json
import random
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
import serial
import zenoh

from gazetable.core.rig import default_rig
from gazetable.core.types import Cue, Marker
from gazetable.drivers.base import StreamInfo
from gazetable.drivers.eventbox import EventBox, encode_line
from gazetable.drivers.fault import write_synthetic_session
from gazetable.service.bus.config import client_config
from gazetable.service.store import open_store
from tests import procs

N = 10_000
pytestmark = pytest.mark.skipif(shutil.which("socat") is None,
                                reason="socat not installed (deploy/apt-packages.txt lists it)")


def junk_line(rng: random.Random) -> bytes:
    """One malformed event box line (newline-terminated, no newline inside)."""
    r = rng.random()
    if r < 0.2:
        return bytes(rng.choice([b for b in range(256) if b not in (10, 13)]) for _ in range(rng.randrange(1, 60))) + b"\n"
    if r < 0.4:  # right shape, wrong checksum
        good = encode_line("BTN", rng.randrange(1, 4), rng.randrange(10**6))
        return good[:-3] + (b"00" if not good.endswith(b"00\n") else b"11") + b"\n"
    if r < 0.6:
        return encode_line(rng.choice(["ZZ", "FLASH?", "btn", ""]), rng.randrange(100))
    if r < 0.8:  # valid checksum, bad fields
        return encode_line("BTN", rng.choice(["x", "-", "9", "99999"]), rng.choice(["", "t", "1e3"]))
    return b"$" + b"A" * rng.randrange(300, 700) + b"*00\n"


def junk_payload(rng: random.Random) -> bytes:
    r = rng.random()
    if r < 0.3:
        return bytes(rng.randrange(256) for _ in range(rng.randrange(1, 50)))
    if r < 0.6:
        return json.dumps({"schema": rng.choice(["gazetable.cue/1", "gazetable.marker/1", "x"]),
                           "t_ns": rng.choice([None, "now", -5, 1.5]), "kind": rng.choice([0, "nope"])}).encode()
    if r < 0.8:
        return json.dumps(rng.choice([[], 7, "cue", None, {"a": [1] * 50}])).encode()
    return b"[" * rng.randrange(1, 200)


def socat(a: Path, b: Path) -> subprocess.Popen:
    proc = subprocess.Popen(["socat", f"pty,raw,echo=0,link={a}", f"pty,raw,echo=0,link={b}"],
                            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    end = time.monotonic() + 5
    while not (a.exists() and b.exists()):
        if time.monotonic() > end:
            proc.kill()
            raise RuntimeError("socat did not create the pty pair")
        time.sleep(0.01)
    return proc


def wait(cond, timeout_s: float = 20.0) -> bool:  # type: ignore[no-untyped-def]
    end = time.monotonic() + timeout_s
    while time.monotonic() < end:
        if cond():
            return True
        time.sleep(0.02)
    return False


def test_ten_thousand_malformed_serial_lines_all_counted(tmp_path):
    a, b = tmp_path / "host", tmp_path / "dev"
    proc = socat(a, b)
    rng = random.Random(9)
    got: list[Marker] = []
    box = EventBox(str(a), on_marker=got.append).start()
    try:
        assert box.wait_connected()
        with serial.Serial(str(b), 115200, timeout=1) as dev:
            lines = [junk_line(rng) for _ in range(N)]
            for i in (1000, 5000, 9000):  # three valid presses among the junk
                lines.insert(i, encode_line("BTN", 1, i))
            for k in range(0, len(lines), 200):
                dev.write(b"".join(lines[k:k + 200]))
            assert wait(lambda: sum(box.parser.counts.values()) >= N + 3), box.parser.counts
        counts = dict(box.parser.counts)
        assert box._thread.is_alive()
    finally:
        box.stop()
        proc.terminate()
        proc.wait(5)
    assert counts.pop("button") == 3 and [m.kind for m in got] == ["trial_start"] * 3
    assert sum(counts.values()) == N and set(counts) <= {"bad_format", "bad_checksum", "unknown_type",
                                                           "bad_field", "too_long"}, counts
    assert box.health().bad_frames == N


def test_running_daemon_survives_zenoh_and_serial_floods(tmp_path):
    rig = default_rig()
    streams = [StreamInfo(sid, s.role, 160, 100, 15.0, has_depth=s.has_depth) for sid, s in rig.sensors.items()]
    session = write_synthetic_session(tmp_path / "s", streams=streams, duration_s=1.0, rig=rig)
    a, b = tmp_path / "host", tmp_path / "dev"
    tty = socat(a, b)
    port, data = procs.free_port(), tmp_path / "data"
    cfg = tmp_path / "g.toml"
    cfg.write_text(f'table_id = "flood"\ndata_dir = "{data}"\n[web]\nport = {procs.free_port()}\n'
                   f'[zenoh]\nlisten = ["tcp/127.0.0.1:{port}"]\nmulticast_scouting = false\n'
                   f'[eventbox]\nurl = "{a}"\n[[devices]]\nkind = "replay"\nfile = "{session}"\nloop = true\n')
    proc = subprocess.Popen([sys.executable, "-m", "gazetable", "run", "--config", str(cfg), "--no-analysis"],
                            env=procs.child_env(), stderr=subprocess.PIPE, stdout=subprocess.DEVNULL, text=True)
    rng = random.Random(3)
    try:
        procs.read_until(proc, "daemon running", timeout_s=40, keep_draining=True)
        with zenoh.open(client_config([f"tcp/127.0.0.1:{port}"], mode="peer")) as z, \
                serial.Serial(str(b), 115200, timeout=1) as dev:
            pubs = [z.declare_publisher(f"gazetable/flood/{k}", congestion_control=zenoh.CongestionControl.BLOCK)
                    for k in ("cue", "marker")]
            assert wait(lambda: all(p.matching_status.matching for p in pubs), 10)
            for i in range(N):
                pubs[i % 2].put(junk_payload(rng))
                if i % 500 == 0:
                    dev.write(b"".join(junk_line(rng) for _ in range(500)))
            pubs[0].put(json.dumps(Cue(time.monotonic_ns(), "robot", "red_box", "c1").to_dict()))
            pubs[1].put(json.dumps(Marker(time.monotonic_ns(), "prompt", "bus", "flood test").to_dict()))
            dev.write(encode_line("BTN", 2, 123))
            time.sleep(3.0)  # let the daemon drain both floods before it is asked to stop
        assert proc.poll() is None, "the daemon died under the floods"
        proc.send_signal(signal.SIGTERM)
        proc.wait(30)
    finally:
        procs.kill_if_running(proc, timeout_s=None)
        tty.terminate()
        tty.wait(5)
    assert proc.returncode == 0
    with open_store(data, readonly=True) as store:
        (s,) = store.list_sessions()
        assert s["state"] == "finished"
        assert [c.cue_id for c in store.cues(s["id"])] == ["c1"]
        marks = sorted((m.source, m.kind) for m in store.markers(s["id"]))
        assert marks == [("bus", "prompt"), ("event_box", "prompt")], marks
