"""The Luxonis OAKs on USB (depthai 3): MXID, USB port, state; opened briefly for the product
name, USB speed and whether the unit carries its factory calibration.

``device_info_dict`` and ``probe_dict`` turn depthai's objects into plain dicts (what the JSON
listing and the test fixtures hold); :func:`oak_from` builds the listing row from them.
"""

from __future__ import annotations

import contextlib
import logging
import os
import sys
from dataclasses import dataclass
from typing import Any, Iterator

logger = logging.getLogger(__name__)


@dataclass(frozen=True, slots=True)
class Oak:
    mxid: str
    port: str  # depthai's device name on USB: the port path, e.g. "1.3"
    state: str
    platform: str
    product: str = ""
    usb_speed: str = ""
    calibrated: bool | None = None  # None: not opened (in use, or probing off)
    cameras: tuple[str, ...] = ()
    notes: tuple[str, ...] = ()


def _enum_name(v: Any) -> str:
    return str(getattr(v, "name", v)).split(".")[-1]


def device_info_dict(info: Any) -> dict[str, str]:
    """A ``dai.DeviceInfo`` as plain fields."""
    return {"deviceId": info.getDeviceId(), "name": info.name, "state": _enum_name(info.state),
            "protocol": _enum_name(info.protocol), "platform": _enum_name(info.platform)}


def probe_dict(device: Any) -> dict[str, Any]:
    """An open ``dai.Device``: product, USB speed, calibration (the eeprom's camera data)."""
    calibrated = bool(device.isCalibrationAvailable())
    cameras: list[str] = []
    if calibrated:
        eeprom = device.readCalibration().getEepromData()
        cameras = sorted(_enum_name(k) for k in eeprom.cameraData)
        calibrated = bool(cameras)
    return {"product": device.getProductName() or device.getDeviceName(), "usb_speed": _enum_name(device.getUsbSpeed()),
            "calibrated": calibrated, "cameras": cameras}


def oak_from(info: dict[str, Any], probe: dict[str, Any] | None, *, probe_error: str = "") -> Oak:
    notes = []
    if probe_error:
        notes.append(f"could not open it: {probe_error} (in use by gazetable.service or another program?)")
    probe = probe or {}
    speed = str(probe.get("usb_speed", ""))
    if speed in ("LOW", "FULL", "HIGH"):
        notes.append(f"USB speed {speed}: colour and depth at 30 fps need a USB 3 port and cable (SUPER)")
    calibrated = probe.get("calibrated")
    if calibrated is False:
        notes.append("no calibration on the unit: its depth cannot be aligned (Luxonis' calibration restores it)")
    return Oak(str(info["deviceId"]), str(info.get("name", "")), str(info.get("state", "")),
               str(info.get("platform", "")), str(probe.get("product", "")), speed, calibrated,
               tuple(probe.get("cameras", ())), tuple(notes))


@contextlib.contextmanager
def _native_output_to_stderr() -> Iterator[None]:
    """depthai's native logger writes to file descriptor 1: keep stdout clean for ``--json``."""
    sys.stdout.flush()
    saved = os.dup(1)
    try:
        os.dup2(2, 1)
        yield
    finally:
        os.dup2(saved, 1)
        os.close(saved)


def list_oaks(*, probe: bool = True) -> tuple[list[Oak], list[str]]:
    """(OAKs found, problems) with depthai over USB only (``DEPTHAI_PROTOCOL=usb``)."""
    from gazetable.drivers.oak import import_depthai

    with _native_output_to_stderr():
        try:
            dai = import_depthai()
            infos = dai.Device.getAllAvailableDevices()
        except (ImportError, RuntimeError) as exc:
            return [], [f"OAKs: none listed (depthai: {exc})"]
        out = []
        for info in infos:
            d = device_info_dict(info)
            probed, error = None, ""
            if probe:
                try:
                    with dai.Device(info) as dev:
                        probed = probe_dict(dev)
                except RuntimeError as exc:
                    error = str(exc)
            out.append(oak_from(d, probed, probe_error=error))
    return out, []
