"""A second daemon on a table id already served on the bus is refused, naming the first process.

Two real ``gazetable run`` processes with their own data directories and web ports, linked by
Zenoh over loopback (the second connects to the first; multicast scouting off). The same-data
directory case (the flock, naming the holder's PID) is covered by
tests/integration/test_daemon.py::test_signal_stops_within_two_seconds.
"""

from __future__ import annotations

import socket
import subprocess
import sys
from pathlib import Path

import pytest

from gazetable.core.rig import default_rig
from gazetable.drivers.base import StreamInfo
from gazetable.drivers.fault import write_synthetic_session
from tests.procs import child_env, free_port, read_until, stop


def write_config(path: Path, *, table: str, data: Path, session: Path, listen: int, connect: int | None) -> Path:
    connect_line = f'connect = ["tcp/127.0.0.1:{connect}"]\n' if connect else ""
    path.write_text(f'table_id = "{table}"\ndata_dir = "{data}"\n[web]\nport = {free_port()}\n'
                    f'[zenoh]\nlisten = ["tcp/127.0.0.1:{listen}"]\n{connect_line}multicast_scouting = false\n'
                    f'[[devices]]\nkind = "replay"\nfile = "{session}"\nloop = true\n')
    return path


def run(cfg: Path, *extra: str) -> subprocess.Popen:
    return subprocess.Popen([sys.executable, "-m", "gazetable", "run", "--config", str(cfg), "--no-analysis", *extra],
                            env=child_env(), stderr=subprocess.PIPE, stdout=subprocess.DEVNULL, text=True)


@pytest.fixture(scope="module")
def session(tmp_path_factory) -> Path:
    rig = default_rig()
    streams = [StreamInfo(sid, s.role, 160, 100, 15.0, has_depth=s.has_depth) for sid, s in rig.sensors.items()]
    return write_synthetic_session(tmp_path_factory.mktemp("lock") / "s", streams=streams, duration_s=1.0, rig=rig)


def test_second_daemon_on_same_table_id_is_refused(session, tmp_path):
    p1, p2 = free_port(), free_port()
    first = run(write_config(tmp_path / "a.toml", table="room7", data=tmp_path / "a", session=session,
                             listen=p1, connect=None))
    try:
        read_until(first, "daemon running", timeout_s=40, keep_draining=True)
        second_cfg = write_config(tmp_path / "b.toml", table="room7", data=tmp_path / "b", session=session,
                                  listen=p2, connect=p1)
        r = subprocess.run([sys.executable, "-m", "gazetable", "run", "--config", str(second_cfg), "--no-analysis",
                            "--seconds", "5"], env=child_env(), capture_output=True, text=True, timeout=60)
        assert r.returncode == 2, r.stderr
        assert f"table 'room7' is already served by process {first.pid} on host {socket.gethostname()}" in r.stderr
        assert "Traceback" not in r.stderr
        # Another table id on the same network starts fine beside it.
        other = write_config(tmp_path / "c.toml", table="room8", data=tmp_path / "c", session=session,
                             listen=free_port(), connect=p1)
        ok = subprocess.run([sys.executable, "-m", "gazetable", "run", "--config", str(other), "--no-analysis",
                             "--seconds", "1"], env=child_env(), capture_output=True, text=True, timeout=60)
        assert ok.returncode == 0, ok.stderr
        assert first.poll() is None  # the first daemon was not disturbed
    finally:
        stop(first, timeout_s=20)
    assert first.returncode == 0
