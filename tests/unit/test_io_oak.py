"""OAK driver host side without a device: clock mapping, intrinsics from a stored calibration,
and a clean, quick failure (then normal reconnects) when no device is attached (drivers/oak.py)."""

from __future__ import annotations

import time

import numpy as np
import pytest

from gazetable.drivers.base import DeviceError
from gazetable.drivers.capture import CaptureThread
from gazetable.drivers.oak import DeviceClockMap, OakDevice, camera_model_from_calibration, import_depthai

K_1080 = [[1500.0, 0.0, 950.0], [0.0, 1498.0, 545.0], [0.0, 0.0, 1.0]]
DIST = [0.1, -0.2, 0.001, -0.002, 0.05] + [0.0] * 9


@pytest.fixture
def calib_json(tmp_path):
    """A calibration JSON written by depthai itself, as a device's EEPROM dump would be."""
    dai = import_depthai()
    c = dai.CalibrationHandler()
    c.setBoardInfo("DM9098", "R3M2E3")
    c.setCameraIntrinsics(dai.CameraBoardSocket.CAM_A, K_1080, 1920, 1080)
    c.setDistortionCoefficients(dai.CameraBoardSocket.CAM_A, DIST)
    c.setCameraType(dai.CameraBoardSocket.CAM_A, dai.CameraModel.Perspective)
    c.setFov(dai.CameraBoardSocket.CAM_A, 68.8)
    path = tmp_path / "calib.json"
    assert c.eepromToJsonFile(str(path))
    return path


def test_intrinsics_from_stored_calibration(calib_json):
    dai = import_depthai()
    calib = dai.CalibrationHandler(str(calib_json))
    cam = camera_model_from_calibration(calib, socket="CAM_A", width=640, height=400)
    s = 400 / 1080  # scaled to cover 640x400, then centre-cropped in x (depthai's keep-aspect rule)
    assert (cam.width, cam.height) == (640, 400)
    assert cam.fx == pytest.approx(1500 * s, rel=1e-5) and cam.fy == pytest.approx(1498 * s, rel=1e-5)
    assert cam.cx == pytest.approx(950 * s - (1920 * s - 640) / 2, abs=1e-3)
    assert cam.cy == pytest.approx(545 * s, abs=1e-3)
    assert cam.dist == pytest.approx(tuple(DIST[:5]), abs=1e-7)
    und = camera_model_from_calibration(calib, socket="CAM_A", width=640, height=400, undistorted=True)
    assert und.dist == (0.0,) * 5 and und.fx == cam.fx
    # the principal point projects back onto itself
    uv, ok = cam.project(np.array([[0.0, 0.0, 1000.0]]))
    assert ok[0] and uv[0] == pytest.approx([cam.cx, cam.cy])


def test_calibration_without_that_camera_is_a_clear_error(calib_json):
    calib = import_depthai().CalibrationHandler(str(calib_json))
    with pytest.raises(DeviceError, match="CAM_B"):
        camera_model_from_calibration(calib, socket="CAM_B", width=640, height=400)
    with pytest.raises(ValueError, match="CAM_Z"):
        camera_model_from_calibration(calib, socket="CAM_Z", width=640, height=400)


def test_clock_map_takes_lower_envelope_and_tracks_offset():
    rng = np.random.default_rng(0)
    m = DeviceClockMap(window=100)
    true_offset = 5_000_000_000
    dev = np.arange(300) * 33_333_333 + 10**9
    latency = rng.exponential(3e6, size=300).astype(np.int64) + 1_000_000  # >= 1 ms, spiky
    for d, lat in zip(dev, latency):
        m.update(int(d), int(d + true_offset + lat))
    # within the window the smallest latency wins: close to the true offset, never below it
    assert 0 <= m.offset_ns - true_offset <= latency[-100:].min()
    assert m.offset_ns - true_offset < 1_200_000
    t = m.to_host(int(dev[-1]) + 10)
    assert t == int(dev[-1]) + 10 + m.offset_ns


def test_clock_map_window_forgets_and_clamps():
    m = DeviceClockMap(window=3)
    for k, off in enumerate([100, 500, 500, 500]):
        m.update(k * 1000, k * 1000 + off)
    assert m.offset_ns == 500  # the 100 sample left the window
    assert m.to_host(10_000, not_after_ns=10_200) == 10_200  # never after arrival
    assert m.to_host(10_000) == 10_500
    assert m.to_host(9_000) == 10_501  # never backwards


def test_clock_map_resets_when_device_clock_restarts():
    m = DeviceClockMap()
    m.update(50_000, 1_050_000)
    m.update(1_000, 9_001_000)  # device rebooted: its clock starts over
    assert m.resets == 1 and m.offset_ns == 9_000_000
    with pytest.raises(ValueError):
        DeviceClockMap().offset_ns


def test_no_device_fails_quickly_naming_mxid(monkeypatch):
    monkeypatch.setenv("DEPTHAI_SEARCH_TIMEOUT", "300")
    dev = OakDevice("18443010D1C2A6F500", sensor_id="oak_child")
    start = time.monotonic()
    with pytest.raises(DeviceError, match="18443010D1C2A6F500.*oak_child.*not found"):
        dev.open()
    assert time.monotonic() - start < 5.0
    dev.close()  # safe after a failed open
    with pytest.raises(DeviceError, match="read before open"):
        dev.read(0.1)


def test_no_device_through_capture_thread_keeps_retrying(monkeypatch):
    monkeypatch.setenv("DEPTHAI_SEARCH_TIMEOUT", "200")
    t = CaptureThread(OakDevice("18443010D1C2A6F500", sensor_id="oak_table", role="table_depth"), lambda f: None)
    time.sleep(1.5)
    h = t.health()
    start = time.monotonic()
    t.stop()
    assert not t.is_alive() and time.monotonic() - start < 2.0
    assert list(h) == ["oak_table"]  # by sensor id even though the device never opened
    assert h["oak_table"].state == "lost" and "not found" in h["oak_table"].message
    assert not t.ended  # a missing OAK is retried, unlike a finished replay


def test_bad_size_rejected():
    with pytest.raises(ValueError, match="oak_child.*multiple"):
        OakDevice(None, sensor_id="oak_child", width=650, height=400)


def _has_oak() -> bool:
    try:
        return bool(import_depthai().Device.getAllAvailableDevices())
    except RuntimeError:
        return False


@pytest.mark.hardware
@pytest.mark.skipif(not _has_oak(), reason="no OAK attached")
def test_real_oak_delivers_aligned_colour_and_depth():
    dev = OakDevice(None, sensor_id="oak_child")
    dev.open()
    try:
        frames = []
        deadline = time.monotonic() + 10
        while len(frames) < 30 and time.monotonic() < deadline:
            frames += dev.read(1.0)
    finally:
        dev.close()
    assert len(frames) == 30
    f = frames[-1]
    assert f.image.shape == (400, 640, 3) and f.depth_mm.shape == (400, 640) and f.depth_mm.dtype == np.uint16
    assert np.all(np.diff([x.t_ns for x in frames]) > 0) and abs(f.t_ns - time.monotonic_ns()) < 1e9
    assert dev.camera is not None and dev.camera.width == 640
