"""Shared helpers for the bus integration tests: free ports, a listener subprocess."""

from __future__ import annotations

import json
import os
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

from tests.procs import free_port

__all__ = ["free_port", "read_lines", "start_listener"]
VENV_BIN = Path(sys.executable).parent


def start_listener(keyexpr: str, endpoint: str, *, count: int, timeout_s: float = 20.0,
                   liveliness: bool = False, mode: str = "peer") -> subprocess.Popen[str]:
    """`gazetable listen --json` in a separate process; returns once it has subscribed."""
    cmd = [sys.executable, "-m", "gazetable", "listen", keyexpr, "--connect", endpoint,
           "--json", "--count", str(count), "--timeout-s", str(timeout_s), "--mode", mode]
    if liveliness:
        cmd.append("--liveliness")
    env = dict(os.environ, DEPTHAI_PROTOCOL="usb", DEPTHAI_TELEMETRY="0")
    proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                            env=env)
    assert proc.stderr is not None
    deadline = time.monotonic() + 30
    while time.monotonic() < deadline:
        line = proc.stderr.readline()
        if line.startswith("listening on"):
            return proc
        if not line and proc.poll() is not None:
            break
    proc.kill()
    raise RuntimeError(f"listener did not start: {proc.stderr.read()}")


def read_lines(proc: subprocess.Popen[str], *, timeout_s: float = 30.0) -> list[dict[str, Any]]:
    out, err = proc.communicate(timeout=timeout_s)
    assert proc.returncode == 0, err
    return [json.loads(line) for line in out.splitlines() if line.strip()]


def collect_lines(proc: subprocess.Popen[str], into: list[dict[str, Any]]) -> None:
    """Append each JSON line ``proc`` prints to ``into`` until it exits (a reader thread's target)."""
    assert proc.stdout is not None
    for line in proc.stdout:
        if line.strip():
            into.append(json.loads(line))
