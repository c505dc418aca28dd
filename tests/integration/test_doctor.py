"""``gazetable doctor`` from outside: on the twin config every row passes or only warns (exit 0);
a config naming a webcam that is not there fails on that webcam's row (exit 1), and a table
configured with real devices but the embedded rig fails the rig rows too."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

from tests.procs import free_port


def doctor(cfg: Path, *args: str) -> tuple[int, dict]:
    p = subprocess.run([sys.executable, "-m", "gazetable", "doctor", "--config", str(cfg), "--json", *args],
                       capture_output=True, text=True, timeout=180, check=False)
    assert "Traceback" not in p.stderr, p.stderr
    return p.returncode, json.loads(p.stdout.strip().splitlines()[-1])


def rows(report: dict, check: str) -> dict[str, dict]:
    return {r["subject"]: r for r in report["rows"] if r["check"] == check}


def test_doctor_on_the_twin_config_passes(tmp_path: Path, data_dir: Path) -> None:
    cfg = tmp_path / "twin.toml"
    cfg.write_text(f'data_dir = "{data_dir}"\n[[devices]]\nkind = "twin"\nname = "twin"\n'
                   f'[zenoh]\nlisten = ["tcp/127.0.0.1:{free_port()}"]\n')
    code, report = doctor(cfg, "--seconds", "2")
    failing = [r for r in report["rows"] if r["status"] == "fail"]
    assert code == 0 and report["ok"] and not failing, failing
    faces = rows(report, "face")
    assert sorted(faces) == ["face_centre", "face_left", "face_right"]
    assert all(r["status"] == "pass" for r in faces.values()), faces
    assert all(r["status"] == "pass" for r in rows(report, "depth").values()) and len(rows(report, "depth")) == 2
    assert rows(report, "model")["face_landmarker.task"]["status"] == "pass"
    assert rows(report, "rig")["embedded default"]["detail"] == "expected for the twin"
    assert {"data directory", "groups", "clock", "zenoh listen", "exposure", "size"} <= {r["check"] for r in report["rows"]}


def test_a_missing_webcam_fails_with_its_row(tmp_path: Path, data_dir: Path) -> None:
    missing = "/dev/v4l/by-id/usb-Missing_Camera_0000-video-index0"
    cfg = tmp_path / "room.toml"
    cfg.write_text(f'data_dir = "{data_dir}"\n[[devices]]\nkind = "webcam"\nname = "cam_left"\npath = "{missing}"\n'
                   '[[devices.streams]]\nsensor_id = "face_left"\nrole = "face_cam"\nwidth = 1280\nheight = 720\n'
                   f'fps = 30\n[zenoh]\nlisten = ["tcp/127.0.0.1:{free_port()}"]\n')
    code, report = doctor(cfg, "--seconds", "0.5")
    assert code == 1 and not report["ok"]
    frames = rows(report, "frames")["face_left"]
    assert frames["status"] == "fail" and missing in frames["detail"] and "no such device path" in frames["detail"]
    assert frames["todo"]
    assert rows(report, "rig")["embedded default"]["status"] == "fail"  # real devices need a calibrated rig
    assert "calibrate sync" in rows(report, "latencies")["rig"]["todo"]
