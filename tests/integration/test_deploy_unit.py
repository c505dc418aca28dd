"""The systemd unit renders, passes `systemd-analyze verify` silently, and scores as hardened."""

import re
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[2]
pytestmark = pytest.mark.skipif(shutil.which("systemd-analyze") is None, reason="systemd-analyze not installed")


def render_unit(dst: Path, *, venv: Path, config: Path, user: str = "gazetable") -> Path:
    text = (ROOT / "deploy" / "gazetable.service.in").read_text()
    text = text.replace("@VENV@", str(venv)).replace("@CONFIG@", str(config)).replace("@USER@", user)
    p = dst / "gazetable.service"
    p.write_text(text)
    return p


def test_unit_verifies_without_a_single_message(tmp_path):
    venv = Path(sys.executable).parent.parent
    unit = render_unit(tmp_path, venv=venv, config=tmp_path / "config.toml")
    assert (venv / "bin" / "gazetable").exists()
    proc = subprocess.run(["systemd-analyze", "verify", str(unit)], capture_output=True, text=True)
    assert proc.returncode == 0
    assert (proc.stdout + proc.stderr).strip() == "", proc.stdout + proc.stderr


def test_unit_is_hardened_and_sets_depthai_env(tmp_path):
    unit = render_unit(tmp_path, venv=Path(sys.executable).parent.parent, config=tmp_path / "c.toml")
    text = unit.read_text()
    for line in ("Type=notify", "Restart=on-failure", "ProtectSystem=strict", "ProtectHome=yes", "PrivateTmp=yes",
                 "NoNewPrivileges=yes", "SupplementaryGroups=video dialout", "StateDirectory=gazetable",
                 "ConfigurationDirectory=gazetable", "Environment=DEPTHAI_PROTOCOL=usb",
                 "Environment=DEPTHAI_TELEMETRY=0"):
        assert line in text.splitlines(), line
    assert re.search(r"^WatchdogSec=\d+", text, re.M)
    proc = subprocess.run(["systemd-analyze", "security", "--offline=true", str(unit)], capture_output=True, text=True)
    m = re.search(r"Overall exposure level for gazetable.service: ([0-9.]+)", proc.stdout)
    assert m, proc.stdout[-500:] + proc.stderr
    assert float(m.group(1)) <= 3.0  # README states the measured score
