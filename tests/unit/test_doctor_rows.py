"""The doctor's rows from measured figures (service/doctor): thresholds, a swapped camera, the
rig's latencies, a box that never answers."""

from __future__ import annotations

import dataclasses

import numpy as np

from gazetable.core.rig import SensorLatency, default_rig
from gazetable.service.config import Config, DeviceConfig, StreamConfig
from gazetable.service.doctor.checks import eventbox_echo_row, rig_rows
from gazetable.service.doctor.sensors import (Expected, SensorStats, depth_valid, rate_and_drops, sensor_rows,
                                              table_mask)

P = 33_333_333


def _by_check(rows):  # noqa: ANN001, ANN202
    return {r.check: r for r in rows}


def test_rate_and_drops_from_stamps() -> None:
    stamps = [k * P for k in range(30) if k not in (10, 11, 20)]
    fps, drops = rate_and_drops(stamps, fps=30.0)
    assert abs(fps - 30.0) < 0.01 and drops == 3
    assert rate_and_drops([5], fps=30.0) == (0.0, 0)


def test_sensor_rows_fail_a_real_camera_and_warn_a_synthetic_one() -> None:
    want = Expected("face_left", "webcam", 1280, 720, 30.0, "MJPG")
    st = SensorStats("face_left", 300, (1280, 720), 14.9, 12, "YUYV", 30.0, 0.0, False, "face in 0 of 6 frames")
    rows = _by_check(sensor_rows(st, want))
    assert rows["rate"].status == "fail" and "14.9 fps of 30" in rows["rate"].detail and rows["rate"].todo
    assert rows["drops"].status == "fail" and rows["format"].status == "warn"
    assert rows["exposure"].status == "fail" and "too dark" in rows["exposure"].detail
    assert rows["face"].status == "fail" and "child's seat" in rows["face"].todo
    twin = _by_check(sensor_rows(st, dataclasses.replace(want, device_kind="twin", fourcc="")))
    assert twin["rate"].status == "warn" and "this computer's speed" in twin["rate"].detail
    assert "format" not in twin
    good = SensorStats("face_left", 300, (1280, 720), 30.0, 0, "MJPG", 120.0, 0.001, True, "face in 6 of 6 frames")
    assert all(r.status == "pass" for r in sensor_rows(good, want))
    gone = sensor_rows(SensorStats("face_left", 0, problem="webcam:face_left: no such device path"), want)
    assert [(r.check, r.status) for r in gone] == [("frames", "fail")] and "no such device path" in gone[0].detail


def test_depth_is_measured_on_the_table_top() -> None:
    rig = default_rig()
    mask = table_mask(rig, "oak_table", (400, 640))
    assert mask is not None and 0.2 < mask.mean() < 0.95
    depth = np.zeros((400, 640), np.uint16)
    depth[mask] = 1200
    assert depth_valid(depth, mask) == 1.0 and depth_valid(depth, None) < 1.0


def test_rig_rows_catch_a_swapped_camera_and_missing_latencies() -> None:
    rig = default_rig()
    oak = dataclasses.replace(rig.sensors["oak_table"], serial="14442C10D13EABCE00",
                              latency=SensorLatency(52_000_000, 1_000_000, 16, "2026-12-21"))
    rig = dataclasses.replace(rig, sensors={**rig.sensors, "oak_table": oak})
    cfg = Config(rig="rig.toml", devices=[DeviceConfig(kind="oak", mxid="18443010B1D4F31200", streams=[
        StreamConfig(sensor_id="oak_table", role="table_depth", width=640, height=400, fps=30)])])
    rows = rig_rows(cfg, rig, serials={"oak_table": "18443010B1D4F31200"}, sensor_ids=["oak_table"])
    swap = next(r for r in rows if r.check == "rig serial")
    assert swap.status == "fail" and "14442C10D13EABCE00, now 18443010B1D4F31200" in swap.detail
    assert "recalibrate" in swap.todo
    lat = [r for r in rows if r.check == "latencies"]
    assert [r.status for r in lat] == ["pass"] and "oak_table 52.0 ms" in lat[0].detail
    rows = rig_rows(cfg, rig, serials={}, sensor_ids=["oak_table"], applied_ms={})
    assert any(r.check == "latencies" and r.status == "fail" and "not applied" in r.detail for r in rows)
    bare = rig_rows(cfg, default_rig(), serials={}, sensor_ids=["oak_table"])
    assert any(r.check == "latencies" and r.status == "fail" and "calibrate sync" in r.todo for r in bare)


def test_a_box_that_never_answers_is_one_failing_row() -> None:
    row = eventbox_echo_row("loop://", baudrate=115200, timeout_s=0.5)  # echoes $PING back, never $HB
    assert row.status == "fail" and "no answer to $PING" in row.detail and "$HB" in row.todo
    row = eventbox_echo_row("/dev/ttyNOPE_gazetable", baudrate=115200, timeout_s=0.5)
    assert row.status == "fail" and "cannot open the port" in row.detail
