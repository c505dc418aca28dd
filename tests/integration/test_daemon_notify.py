"""systemd notify from a real daemon process: READY, WATCHDOG from the frame loop, STOPPING."""

from __future__ import annotations

import os
import signal
import socket
import subprocess
import sys
import time


def test_ready_watchdog_stopping(five_sensor_session, tmp_path):
    path = str(tmp_path / "notify.sock")
    sock = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
    sock.bind(path)
    sock.settimeout(30.0)
    env = dict(os.environ, NOTIFY_SOCKET=path, WATCHDOG_USEC="200000", GAZETABLE_DATA_DIR=str(tmp_path / "d"))
    proc = subprocess.Popen([sys.executable, "-m", "gazetable", "replay", str(five_sensor_session), "--loop",
                             "--no-analysis"], env=env, stderr=subprocess.DEVNULL)
    got: list[str] = []
    try:
        got.append(sock.recv(4096).decode())
        assert got[0].startswith("READY=1") and "STATUS=" in got[0]
        t0 = time.monotonic()
        while time.monotonic() - t0 < 1.5:
            got.append(sock.recv(4096).decode())
        pings = got.count("WATCHDOG=1")
        assert pings >= 5, got  # every 0.1 s (half of WATCHDOG_USEC) from the frame loop
        proc.send_signal(signal.SIGTERM)
        while (msg := sock.recv(4096).decode()) != "STOPPING=1":
            assert msg == "WATCHDOG=1", msg
        assert proc.wait(30) == 0
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
        sock.close()
