"""The doctor's checks beyond the sensors: event box, Zenoh, model, data directory, groups, clock, rig.

``real`` says the config names real devices (webcams, OAKs): the table in a therapy room, where
the embedded default rig, unmeasured latencies or an unsynchronised clock are failures. For the
twin they are expected and only warn.
"""

from __future__ import annotations

import ctypes
import ctypes.util
import grp
import os
import pwd
import shutil
import socket
import tempfile
import threading
import time
from pathlib import Path
from typing import Any

from gazetable.core.models import FACE_LANDMARKER, ModelError, model_path, verify_model
from gazetable.core.rig import Rig
from gazetable.service.config import Config, ZenohConfig
from gazetable.service.doctor.report import Row, failed, passed, warned

SERVICE_USER = "gazetable"
MIN_FREE_BYTES = 2 << 30
TIME_ERROR = 5  # adjtimex(2): the kernel clock is not synchronised


def has_real_devices(config: Config) -> bool:
    return any(d.kind in ("webcam", "oak") for d in config.devices)


def model_row(data_dir: Path) -> Row:
    path = model_path(data_dir=data_dir)
    try:
        verify_model(path)
    except ModelError as exc:
        return failed("model", FACE_LANDMARKER.filename, str(exc), "gazetable models fetch")
    return passed("model", FACE_LANDMARKER.filename, f"{path}, sha256 {FACE_LANDMARKER.sha256[:12]}...")


def data_dir_row(data_dir: Path) -> Row:
    try:
        data_dir.mkdir(parents=True, exist_ok=True)
        with tempfile.NamedTemporaryFile(dir=data_dir, prefix=".doctor-"):
            pass
        free = shutil.disk_usage(data_dir).free
    except OSError as exc:
        return failed("data directory", str(data_dir), f"not writable: {exc.strerror or exc}",
                      f"chown it to the service user ({SERVICE_USER}) or set data_dir in the config")
    detail = f"writable, {free / 2**30:.1f} GiB free"
    return passed("data directory", str(data_dir), detail) if free >= MIN_FREE_BYTES else failed(
        "data directory", str(data_dir), detail, f"free at least {MIN_FREE_BYTES >> 30} GiB (or move data_dir)")


def groups_row(config: Config) -> Row:
    need = sorted({"video" for d in config.devices if d.kind in ("webcam", "oak")}
                  | ({"dialout"} if config.eventbox is not None and config.eventbox.url.startswith("/dev/") else set()))
    try:
        user = pwd.getpwnam(SERVICE_USER)
        who, gids = SERVICE_USER, {g.gr_gid for g in grp.getgrall() if SERVICE_USER in g.gr_mem} | {user.pw_gid}
    except KeyError:  # not installed as a service (a developer's machine): the user running this
        who, gids = pwd.getpwuid(os.getuid()).pw_name, set(os.getgroups()) | {os.getgid()}
    if not need:
        return passed("groups", who, "no configured device needs video or dialout")
    missing = []
    for g in need:
        try:
            if grp.getgrnam(g).gr_gid not in gids and who != "root":
                missing.append(g)
        except KeyError:
            missing.append(g)
    return passed("groups", who, f"member of {', '.join(need)}") if not missing else failed(
        "groups", who, f"not in group(s) {', '.join(missing)}", f"sudo usermod -aG {','.join(missing)} {who}")


def clock_row(*, real: bool) -> Row:
    buf = ctypes.create_string_buffer(512)  # struct timex, read only (modes = 0)
    try:
        state = ctypes.CDLL(ctypes.util.find_library("c"), use_errno=True).adjtimex(buf)
    except (OSError, AttributeError) as exc:
        return warned("clock", "system clock", f"synchronisation unknown ({exc})")
    if state != TIME_ERROR:
        return passed("clock", "system clock", "synchronised (NTP)")
    detail = "not synchronised: session times in reports and the clinic store may be off"
    if real:
        return failed("clock", "system clock", detail, "sudo timedatectl set-ntp true (and network to a time server)")
    return warned("clock", "system clock", detail + " (the twin needs no wall clock)")


def _endpoint(ep: str) -> tuple[str, str, int | None]:
    proto, _, addr = ep.partition("/")
    if proto == "unixsock-stream":
        return proto, addr, None
    host, _, port = addr.rpartition(":")
    return proto, host.strip("[]"), int(port) if port.isdigit() else None


def zenoh_rows(z: ZenohConfig, *, own_listen: bool = False) -> list[Row]:
    """Listen endpoints free to bind (or this service's own), connect endpoints answering."""
    rows = []
    for ep in z.listen:
        proto, host, port = _endpoint(ep)
        if own_listen:
            rows.append(passed("zenoh listen", ep, "this service's bus listens here"))
        elif proto in ("tcp", "tls", "udp", "quic") and port is not None:
            kind = socket.SOCK_DGRAM if proto in ("udp", "quic") else socket.SOCK_STREAM
            try:
                with socket.socket(socket.AF_INET6 if ":" in host else socket.AF_INET, kind) as s:
                    s.bind((host, port))
                rows.append(passed("zenoh listen", ep, "free to listen on"))
            except OSError as exc:
                rows.append(failed("zenoh listen", ep, f"cannot listen: {exc.strerror or exc}",
                                   "is gazetable.service running (stop it before `gazetable doctor`)? else change "
                                   "zenoh.listen"))
        else:
            rows.append(passed("zenoh listen", ep, "not checked for this protocol"))
    for ep in z.connect:
        proto, host, port = _endpoint(ep)
        if proto in ("tcp", "tls") and port is not None:
            try:
                socket.create_connection((host, port), timeout=1.0).close()
                rows.append(passed("zenoh connect", ep, "answers"))
            except OSError as exc:
                rows.append(failed("zenoh connect", ep, f"unreachable: {exc.strerror or exc}",
                                   "is the clinic router running, and the network up?"))
        elif proto == "unixsock-stream":
            rows.append(passed("zenoh connect", ep, "socket exists") if Path(host).exists() else failed(
                "zenoh connect", ep, "no such socket", "start the router that owns it"))
        else:
            rows.append(warned("zenoh connect", ep, f"{proto} not checked"))
    return rows


def rig_rows(config: Config, rig: Rig, *, serials: dict[str, str], sensor_ids: list[str],
             applied_ms: dict[str, float] | None = None) -> list[Row]:
    """The rig: calibrated for this table, for these very devices, with measured latencies."""
    real = has_real_devices(config)
    rows = []
    if config.rig is None:
        rows.append(failed("rig", "embedded default", "this table is not calibrated",
                           "print the board and run the wizard: gazetable calibrate board, capture, run; then set "
                           "`rig = ...` in the config") if real else
                    passed("rig", "embedded default", "expected for the twin"))
    else:
        rows.append(passed("rig", str(config.rig), f"{rig.name or 'rig'} of {rig.date or '?'}"))
    for sid in sensor_ids:
        have, want = serials.get(sid, ""), rig.sensors[sid].serial if sid in rig.sensors else ""
        if have and want and have != want:
            rows.append(failed("rig serial", sid, f"calibrated with device {want}, now {have}: the device was swapped",
                               "recalibrate: gazetable calibrate capture and run, then gazetable calibrate sync"))
    measured = {sid: rig.sensors[sid].latency for sid in sensor_ids if rig.sensors[sid].latency is not None}
    missing = [sid for sid in sensor_ids if sid not in measured]
    if missing:
        detail = f"no measured latency for {', '.join(missing)}"
        rows.append(failed("latencies", "rig", detail, "gazetable calibrate sync (with the event box in view)")
                    if real else warned("latencies", "rig", detail + " (the twin's are simulated; `calibrate sync` "
                                        "measures them)"))
    if measured:
        parts = ", ".join(f"{sid} {lat.offset_ns / 1e6:.1f} ms (+-{lat.spread_ns / 1e6:.1f})"
                          for sid, lat in sorted(measured.items()))
        date = max(lat.date for lat in measured.values())
        if applied_ms is not None:
            off = [sid for sid, lat in measured.items() if abs(applied_ms.get(sid, 0.0) - lat.offset_ns / 1e6) > 1e-3]
            if off:
                rows.append(failed("latencies", "synchronizer", f"rig latencies of {', '.join(off)} not applied",
                                   "restart the service (it reads the rig at start)"))
            parts += "; applied to every frame"
        rows.append(passed("latencies", "rig", f"measured {date}: {parts}"))
    return rows


def eventbox_echo_row(url: str, *, baudrate: int, timeout_s: float = 2.0) -> Row:
    """Open the box (the service's driver), send ``$PING``, wait for its ``$HB``."""
    from gazetable.drivers.eventbox import EventBox

    got = threading.Event()
    box = EventBox(url, on_marker=lambda _m: None, baudrate=baudrate,
                   on_line=lambda fields, _rx: got.set() if fields[0] == "HB" else None)
    box.start()
    try:
        if not box.wait_connected(timeout_s):
            return failed("event box", url, f"cannot open the port ({box.health().message or 'no such port'})",
                          "check the cable and `gazetable devices`; the service user needs group dialout")
        got.clear()
        t0 = time.monotonic()
        box.send("PING")
        if not got.wait(timeout_s):
            return failed("event box", url, f"no answer to $PING within {timeout_s:g} s",
                          "check eventbox.url and eventbox.baudrate; its firmware must answer $PING with $HB")
        return passed("event box", url, f"answers $PING in {1000 * (time.monotonic() - t0):.0f} ms")
    finally:
        box.stop()


def eventbox_health_row(url: str, health: Any) -> Row:
    """The running service's box: heartbeats arriving."""
    if health.state == "ok":
        return passed("event box", url, f"heartbeat {health.last_frame_age_s:.1f} s ago")
    return failed("event box", url, f"{health.state}: {health.message or 'no heartbeat'}",
                  "check the cable; the box sends $HB every second")
