"""The event box over real serial transports: pyserial's loop:// and a socat pty pair
(including a reconnect after the link goes away)."""

from __future__ import annotations

import shutil
import subprocess
import time
from pathlib import Path

import pytest
import serial

from gazetable.core.types import Marker
from gazetable.drivers.eventbox import EventBox, encode_line, parse_line


def _wait(cond, timeout_s: float = 5.0) -> bool:  # type: ignore[no-untyped-def]
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if cond():
            return True
        time.sleep(0.01)
    return False


def test_loop_url_markers_and_echoed_command_counted() -> None:
    got: list[Marker] = []
    with EventBox("loop://", on_marker=got.append) as box:
        assert box.wait_connected()
        assert box.health().state == "stalled"  # connected, no heartbeat yet
        assert box.send("HB", 100)
        assert box.send("BTN", 1, 200)
        assert box.flash(duration_ms=50)  # loop:// echoes it: a host command, counted unknown
        assert _wait(lambda: box.parser.counts["unknown_type"] == 1)
        assert box.health().state == "ok"
    assert [m.kind for m in got] == ["trial_start"]
    assert box.health().state == "lost"


def _socat(a: Path, b: Path) -> subprocess.Popen[bytes]:
    proc = subprocess.Popen(["socat", f"pty,raw,echo=0,link={a}", f"pty,raw,echo=0,link={b}"],
                            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    if not _wait(lambda: a.exists() and b.exists()):
        proc.kill()
        raise RuntimeError("socat did not create the pty pair")
    return proc


@pytest.mark.skipif(shutil.which("socat") is None,
                    reason="socat not installed (deploy/apt-packages.txt lists it)")
def test_socat_pty_pair_with_reconnect(tmp_path: Path) -> None:
    a, b = tmp_path / "box_host", tmp_path / "box_dev"
    proc = _socat(a, b)
    got: list[Marker] = []
    box = EventBox(str(a), on_marker=got.append, backoff_max_s=0.2).start()
    try:
        assert box.wait_connected()
        with serial.Serial(str(b), 115200, timeout=1) as dev:
            dev.write(encode_line("HB", 10) + encode_line("BTN", 3, 20) + b"garbage\n")
            assert _wait(lambda: len(got) == 1)
            assert box.flash(duration_ms=80)
            assert parse_line(dev.readline()) == ["FLASH", "80"]
            dev.write(encode_line("LED", 30, 80))
            assert _wait(lambda: len(got) == 2)
        proc.terminate()
        proc.wait(timeout=5)
        assert _wait(lambda: box.health().state == "lost")
        proc = _socat(a, b)
        assert _wait(lambda: box.reconnects == 1 and box.wait_connected(0.05), timeout_s=10)
        with serial.Serial(str(b), 115200, timeout=1) as dev:
            dev.write(encode_line("BTN", 4, 40))
            assert _wait(lambda: len(got) == 3)
    finally:
        box.stop()
        proc.terminate()
        proc.wait(timeout=5)
    assert [m.kind for m in got] == ["reward", "sync_flash", "trial_end"]
    assert box.parser.counts["bad_format"] == 1
