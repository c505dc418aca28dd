"""The robot's head pose on the bus moves the robot target in the published attention.

``gazetable run --gaze observation`` (perception bypassed: the twin's exact gaze) on a scenario
whose child looks 30 deg beside the robot: "elsewhere" while the robot sends no pose; the
reference robot client (``gazetable robot``, its own process) sends its head there at 10 Hz (all of them
taken) and attention says "robot"; when it stops, after 1 s the rig's point is back, flagged stale in the
published objects. Malformed and stale poses sent meanwhile are counted, nothing crashes.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
import threading
import time
from pathlib import Path
from typing import Any

import zenoh

from gazetable.service.bus import client_config
from tests.integration.bus_helpers import collect_lines, free_port, start_listener
from tests.procs import communicate_or_diagnose

TABLE = "rpose"
POINT = (620.0, -730.0, 380.0)  # 30 deg to the child's right of the robot's head (rig: 650, 0, 350)
ENV = dict(os.environ, DEPTHAI_PROTOCOL="usb", DEPTHAI_TELEMETRY="0")


def _targets(lines: list[dict[str, Any]], t0: float, t1: float) -> list[str]:
    return [m["payload"]["map_target"] for m in list(lines)
            if m["key"].endswith("/attention") and t0 <= m["rx_ns"] / 1e9 < t1]


def _wait_for(lines: list[dict[str, Any]], want: str, *, since: float, timeout_s: float, n: int = 5) -> float | None:
    end = time.monotonic() + timeout_s
    while time.monotonic() < end:
        got = _targets(lines, since, time.monotonic())
        if len(got) >= n and got[-n:] == [want] * n:
            return time.monotonic()
        time.sleep(0.1)
    return None


def test_a_robot_pose_moves_the_robot_target_and_its_absence_falls_back(tmp_path: Path) -> None:
    scen = tmp_path / "beside_robot.toml"
    scen.write_text(f'name = "beside_robot"\nduration_s = 120.0\nfps = 10.0\n[blinks]\nrate_per_min = 0.0\n'
                    f'[[script]]\nlook_at = "point"\npoint_mm = [{POINT[0]}, {POINT[1]}, {POINT[2]}]\nhold_s = 120.0\n',
                    encoding="utf-8")
    ep = f"tcp/127.0.0.1:{free_port()}"
    cfg = tmp_path / "cfg.toml"
    cfg.write_text(f'table_id = "{TABLE}"\ndata_dir = "{tmp_path / "data"}"\n[zenoh]\nlisten = ["{ep}"]\n'
                   f'[[devices]]\nkind = "twin"\nname = "twin"\nscenario = "{scen}"\nloop = false\n'
                   f'[[devices.streams]]\nsensor_id = "oak_child"\nrole = "child_depth"\nwidth = 640\nheight = 400\n'
                   f'fps = 10\n', encoding="utf-8")
    daemon = subprocess.Popen([sys.executable, "-m", "gazetable", "run", "--config", str(cfg), "--seconds", "75",
                               "--gaze", "observation", "--gaze-noise", "0", "--no-web"],
                              stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True, env=ENV)
    listener = None
    try:
        listener = start_listener(f"gazetable/{TABLE}/*", ep, count=0, timeout_s=80.0)
        lines: list[dict[str, Any]] = []
        threading.Thread(target=collect_lines, args=(listener, lines), daemon=True).start()
        assert _wait_for(lines, "elsewhere", since=0.0, timeout_s=50.0), _targets(lines, 0, 1e12)[-20:]
        robot = subprocess.Popen([sys.executable, "-m", "gazetable", "robot", "--table", TABLE, "--connect", ep,
                                  "--quiet", "--no-captions", "--duration-s", "6",
                                  "--head-offset-mm", f"{POINT[0] - 650},{POINT[1]},{POINT[2] - 350}"],
                                 stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=ENV)
        t_robot = time.monotonic()
        seen_robot = _wait_for(lines, "robot", since=t_robot, timeout_s=40.0)  # the client starts, registers, sends
        with zenoh.open(client_config([ep], mode="peer")) as z:  # bad poses while the good ones flow
            pub = z.declare_publisher(f"gazetable/{TABLE}/robot/pose")
            time.sleep(0.5)
            pub.put(b"{not json")
            pub.put(json.dumps({"schema": "gazetable.robot_pose/1", "t_ns": 1, "position_mm": [600, 0, 300],
                                "orientation_wxyz": [0, 0, 0, 3]}).encode())
            pub.put(json.dumps({"schema": "gazetable.robot_pose/1", "t_ns": 1, "position_mm": [600, 0, 300],
                                "orientation_wxyz": [0, 0, 0, 1]}).encode())  # older than the client's: stale
            time.sleep(0.3)
        out, err = communicate_or_diagnose(robot, timeout_s=30, what="gazetable robot")
        t_gone = time.monotonic()
        back = _wait_for(lines, "elsewhere", since=t_gone, timeout_s=8.0)
        time.sleep(1.5)  # an objects message after the fall-back
    finally:
        if daemon.poll() is None:
            daemon.send_signal(2)
        _, derr = communicate_or_diagnose(daemon, timeout_s=40, what="gazetable run")
        if listener is not None:
            listener.terminate()
            listener.wait(timeout=10)
    assert robot.returncode == 0, err
    assert seen_robot is not None, (_targets(lines, t_robot, 1e12)[-30:], err, derr[-3000:])
    sent = int(out.split("sent ")[1].split()[0])
    assert 45 <= sent <= 70  # 10 Hz for the client's 6 s
    assert back is not None  # the rig's point again once poses stop (the 1 s hold: tests/unit/test_robot_pose.py)
    robots = [o for m in lines if m["key"].endswith("/objects") and m["rx_ns"] / 1e9 > back
              for o in m["payload"]["objects"] if o["object_id"] == "robot"]
    assert robots and robots[-1]["stale"] and tuple(robots[-1]["centroid_mm"]) == (650.0, 0.0, 350.0)
    assert "ignored malformed robot_pose message" in derr
    stats = next(ln for ln in derr.splitlines() if "robot poses:" in ln)
    taken = int(stats.split("robot poses: ")[1].split()[0])
    assert sent - 5 <= taken <= sent and " 1 malformed" in stats and " 1 stale" in stats, stats
    assert daemon.returncode == 0, derr[-3000:]
