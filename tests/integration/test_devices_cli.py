"""``gazetable devices``, ``devices config`` and ``devices udev`` through the CLI, on the listing
recorded in tests/fixtures/devices, and as subprocesses where the process matters (stdout kept
clean of depthai's native log for ``--json``, a real terminal for the questions)."""

from __future__ import annotations

import json
import os
import subprocess
import sys
import time
import tomllib
from pathlib import Path

import pytest
from typer.testing import CliRunner

from gazetable.cli.main import app
from gazetable.drivers.discovery.rules import parse_rules
from tests.device_fixtures import recorded_listing

ASSIGN = ("face_left=A1B2C3D4,face_centre=pci-0000:00:14.0-usb-0:2:1.0,face_right=/dev/video6,"
          "oak_child=14442C10D13EABCE00,oak_table=18443010B1D4F31200,eventbox=/dev/ttyACM0")


def gazetable(*args: str, timeout_s: float = 60.0) -> subprocess.CompletedProcess[str]:
    return subprocess.run([sys.executable, "-m", "gazetable", *args], capture_output=True, text=True,
                          timeout=timeout_s, check=False, stdin=subprocess.DEVNULL)


def cli(*args: str):  # noqa: ANN201 - click's Result
    r = CliRunner().invoke(app, list(args))
    r.text = " ".join(r.output.split())
    return r


@pytest.fixture()
def listing(tmp_path: Path) -> Path:
    f = tmp_path / "listing.json"
    f.write_text(json.dumps(recorded_listing().to_dict()))
    return f


def test_listing_this_machine_never_crashes() -> None:
    p = gazetable("devices", "--json", "--no-probe")
    assert p.returncode == 0, p.stderr
    d = json.loads(p.stdout)
    assert d["schema"] == "gazetable.devices/1" and isinstance(d["webcams"], list)
    r = cli("devices", "--no-probe")
    assert r.exit_code == 0 and "webcams" in r.output and "OAK depth units" in r.output, r.output


def test_config_from_the_listing_passes_config_check(tmp_path: Path, listing: Path) -> None:
    out = tmp_path / "config.toml"
    p = cli("devices", "config", "--listing", str(listing), "--assign", ASSIGN, "--out", str(out),
                  "--table-id", "room3")
    assert p.exit_code == 0, p.output
    assert "face_right: no MJPG" in p.text
    check = cli("config", "check", str(out))
    assert check.exit_code == 0 and "OK" in check.output, check.output
    cfg = tomllib.loads(out.read_text())
    devs = {d["name"]: d for d in cfg["devices"]}
    assert devs["face_left"]["path"] == "/dev/gazetable-face-left"
    assert devs["face_left"]["streams"][0] | {} == {"sensor_id": "face_left", "role": "face_cam", "width": 1280,
                                                    "height": 720, "fps": 30.0}
    assert (devs["face_right"]["streams"][0]["width"], devs["face_right"]["streams"][0]["height"]) == (640, 480)
    assert devs["oak_table"]["mxid"] == "18443010B1D4F31200" and devs["oak_table"]["streams"][0]["role"] == "table_depth"
    assert cfg["eventbox"]["url"] == "/dev/gazetable-eventbox" and cfg["table_id"] == "room3"
    by_path = tmp_path / "by_path.toml"
    p = cli("devices", "config", "--listing", str(listing), "--assign", ASSIGN, "--out", str(by_path), "--by-path")
    assert p.exit_code == 0, p.output
    devs = {d["name"]: d for d in tomllib.loads(by_path.read_text())["devices"]}
    assert devs["face_centre"]["path"] == "/dev/v4l/by-path/pci-0000:00:14.0-usb-0:2:1.0-video-index0"
    assert devs["face_left"]["path"].startswith("/dev/v4l/by-id/usb-046d_HD_Pro_Webcam_C920_A1B2C3D4")


def test_udev_rules_from_the_listing_parse(tmp_path: Path, listing: Path) -> None:
    out = tmp_path / "99-gazetable.rules"
    p = cli("devices", "udev", "--listing", str(listing), "--assign", ASSIGN, "--out", str(out))
    assert p.exit_code == 0, p.output
    names = {pair.value for rule in parse_rules(out.read_text()) for pair in rule if pair.key == "SYMLINK"}
    assert names == {"gazetable-face-left", "gazetable-face-centre", "gazetable-face-right", "gazetable-eventbox"}


def test_the_terminal_asks_which_camera_is_which(tmp_path: Path, listing: Path) -> None:
    """On a terminal, each face camera, each OAK and the event box port are asked for by number."""
    out = tmp_path / "asked.toml"
    master, slave = os.openpty()
    proc = subprocess.Popen([sys.executable, "-m", "gazetable", "devices", "config", "--listing", str(listing),
                             "--out", str(out)], stdin=slave, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    os.close(slave)
    try:
        # face_right: the C920 (1); face_centre: the first cheap camera (1 of the rest); face_left: none (0);
        # oak_child: 2 (the LITE); oak_table: the one left; event box: the Arduino
        for answer in ("1", "1", "0", "2", "1", "1"):
            time.sleep(0.3)
            os.write(master, f"{answer}\n".encode())
        stdout, stderr = proc.communicate(timeout=60)
    finally:
        os.close(master)
    assert proc.returncode == 0, stdout + stderr
    assert "which webcam is face right" in stdout and "which OAK is oak_child" in stdout
    devs = {d["name"]: d for d in tomllib.loads(out.read_text())["devices"]}
    assert sorted(devs) == ["face_centre", "face_right", "oak_child", "oak_table"]
    assert devs["oak_child"]["mxid"] == "18443010B1D4F31200" and "face_left: no webcam assigned" in stderr


def test_bad_assignments_write_nothing(tmp_path: Path, listing: Path) -> None:
    out = tmp_path / "config.toml"
    p = cli("devices", "config", "--listing", str(listing), "--assign", "face_left=NOPE", "--out", str(out))
    assert p.exit_code == 2 and "face_left=NOPE: no such device" in p.text and not out.exists()
    p = cli("devices", "config", "--listing", str(listing), "--assign", "nose=A1B2C3D4", "--out", str(out))
    assert p.exit_code == 2 and "unknown sensor(s) ['nose']" in p.text and not out.exists()
    p = cli("devices", "config", "--listing", str(listing), "--out", str(out))  # no terminal, nothing given
    assert p.exit_code == 2 and "no device assigned" in p.text and not out.exists()
    (tmp_path / "junk.json").write_text("{}")
    p = cli("devices", "udev", "--listing", str(tmp_path / "junk.json"), "--out", str(out))
    assert p.exit_code == 2 and "not a device listing" in p.text and not out.exists()
