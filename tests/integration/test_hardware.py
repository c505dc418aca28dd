"""Hardware in the loop: with a real webcam or OAK attached and ``GAZETABLE_HW=1``, the bring-up
path on the devices found: `gazetable devices --json`, a config from `devices config`, then
`gazetable doctor` and a 60 s `gazetable record`. Without, every test skips and says why."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

pytestmark = pytest.mark.hardware

FRAME_SHARE = 0.9  # of the configured rate, over the 60 s capture


def gazetable(*args: str, timeout_s: float) -> subprocess.CompletedProcess[str]:
    return subprocess.run([sys.executable, "-m", "gazetable", *args], capture_output=True, text=True,
                          timeout=timeout_s, check=False, stdin=subprocess.DEVNULL)


@pytest.fixture(scope="module")
def hardware_config(tmp_path_factory: pytest.TempPathFactory) -> Path:
    if os.environ.get("GAZETABLE_HW") != "1":
        pytest.skip("no hardware run: set GAZETABLE_HW=1 with a webcam or an OAK attached")
    root = tmp_path_factory.mktemp("hw")
    p = gazetable("devices", "--json", timeout_s=120)
    assert p.returncode == 0, p.stderr
    listing = json.loads(p.stdout)
    cams, oaks = listing["webcams"], listing["oaks"]
    if not cams and not oaks:
        pytest.skip(f"GAZETABLE_HW=1 but no webcam or OAK found ({'; '.join(listing['problems']) or 'nothing listed'})")
    (root / "listing.json").write_text(p.stdout)
    faces = ["face_right", "face_centre", "face_left"]
    assign = [f"{sid}={cam['node']}" for sid, cam in zip(faces, cams)]
    assign += [f"{sid}={oak['mxid']}" for sid, oak in zip(["oak_child", "oak_table"], oaks) if oak["calibrated"]]
    cfg = root / "config.toml"
    p = gazetable("devices", "config", "--listing", str(root / "listing.json"), "--assign", ",".join(assign),
                  "--out", str(cfg), "--by-path", "--data-dir", str(root / "data"), timeout_s=60)
    assert p.returncode == 0, p.stdout + p.stderr
    return cfg


def test_doctor_on_the_attached_devices(hardware_config: Path) -> None:
    p = gazetable("doctor", "--config", str(hardware_config), "--json", "--seconds", "5", timeout_s=180)
    assert p.returncode in (0, 1), p.stderr
    report = json.loads(p.stdout.strip().splitlines()[-1])
    device_rows = [r for r in report["rows"] if r["check"] in ("frames", "size", "rate", "drops")]
    assert device_rows, report
    failing = [r for r in device_rows if r["status"] == "fail"]
    assert not failing, failing  # a bench table may lack a rig or light; its devices must deliver


def test_a_60_s_capture(hardware_config: Path, tmp_path: Path) -> None:
    import tomllib

    out = tmp_path / "session"
    p = gazetable("record", "--config", str(hardware_config), "--out", str(out), "--seconds", "60", timeout_s=240)
    assert p.returncode == 0, p.stderr
    manifest = json.loads((out / "manifest.json").read_text())
    fps = {s["sensor_id"]: s["fps"] for d in tomllib.loads(hardware_config.read_text())["devices"] for s in d["streams"]}
    counts = {s["sensor_id"]: s["frame_count"] for s in manifest["streams"]}
    for sid, rate in fps.items():
        assert counts.get(sid, 0) >= FRAME_SHARE * 60 * rate, (sid, counts.get(sid), rate)
