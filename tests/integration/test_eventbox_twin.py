"""The sync flash measured on the twin: its event-box LED flashes, each camera adds a known
latency to its frame stamps (scenario ``[led] latency_ms``), and the estimates recover them."""

from __future__ import annotations

import os
from pathlib import Path

import pytest

import dataclasses

from gazetable.core.rig import Rig, default_rig
from gazetable.core.types import Marker
from gazetable.core.types import Frame
from gazetable.drivers.eventbox_sync import measure_latency

LAT_MS = {"face_left": 25.0, "face_right": 95.0}
PERIOD_S, ON_S, OFFSET_S, FPS, DURATION_S = 0.37, 0.12, 0.3, 30.0, 3.4

SCENARIO = f"""
name = "flash_sync"
duration_s = {DURATION_S}
fps = {FPS}
[blinks]
rate_per_min = 0.0
[led]
period_s = {PERIOD_S}
on_s = {ON_S}
offset_s = {OFFSET_S}
latency_ms = {{ {", ".join(f"{k} = {v}" for k, v in LAT_MS.items())} }}
[[script]]
look_at = "robot"
hold_s = {DURATION_S}
"""


def _small_rig() -> Rig:
    """The default rig with the face cameras at 640x360 (same view), to keep rendering cheap."""
    rig = default_rig()
    sensors = {k: dataclasses.replace(v, camera=v.camera.scaled(640, 360))
               if k in LAT_MS else v for k, v in rig.sensors.items()}
    return dataclasses.replace(rig, sensors=sensors)


def test_twin_led_gives_known_latencies(tmp_path: Path) -> None:
    os.environ.setdefault("DEPTHAI_PROTOCOL", "usb")
    try:
        from gazetable.drivers.twin.device import TwinDevice
    except ImportError as exc:  # the twin's GL stack is an optional part of a build
        pytest.skip(f"twin not available: {exc}")
    scen = tmp_path / "flash_sync.toml"
    scen.write_text(SCENARIO)
    dev = TwinDevice(scen, rig=_small_rig(), realtime=False, loop=False,
                     sensor_ids=sorted(LAT_MS), with_ids=False)
    frames: list[Frame] = []
    truth_latency: dict[str, int] = {}
    host_of_scene0: int | None = None
    with dev:
        for _ in range(int(DURATION_S * FPS) - 1):
            for f in dev.read(timeout_s=5.0):
                frames.append(f)
                assert f.truth is not None
                truth_latency[f.sensor_id] = int(f.truth["latency_ns"])
                if host_of_scene0 is None:  # host time of scene time 0
                    host_of_scene0 = f.t_ns - f.truth["latency_ns"] - int(f.truth["t_s"] * 1e9)
    assert host_of_scene0 is not None
    n = int((DURATION_S - OFFSET_S) / PERIOD_S) + 1
    flashes = [Marker(host_of_scene0 + int((OFFSET_S + k * PERIOD_S) * 1e9), "sync_flash",
                      "event_box", f"dur_ms={int(ON_S * 1000)}") for k in range(n)]
    off = measure_latency(frames, flashes, max_lag_ns=200_000_000)
    for sid in LAT_MS:
        assert sid in off, f"{sid} never saw the LED"
        print(f"{sid}: estimated {off[sid].offset_ns / 1e6:.2f} ms, "
              f"true {truth_latency[sid] / 1e6:.2f} ms, {off[sid].flashes_used} flashes")
        assert off[sid].flashes_used >= n - 2
        # The frame period is 33 ms; the two-edge estimate is within a few ms of the truth.
        assert abs(off[sid].offset_ns - truth_latency[sid]) < 6e6, (sid, off[sid],
                                                                   truth_latency[sid])
