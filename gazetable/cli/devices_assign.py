"""Which found device is which rig sensor, and the config and udev rules that follow from it.

An assignment maps the rig's sensors (the face cameras, the depth units) and ``eventbox`` to
devices of a :class:`~gazetable.drivers.discovery.listing.Listing`: from ``--assign
face_left=SERIAL,oak_child=MXID,eventbox=/dev/ttyACM0`` (a webcam by serial, USB port path,
node or link; an OAK by MXID; the box by port or serial), else asked on a terminal. Webcams
get the stable names ``/dev/gazetable-face-left`` ... that the rules create; a starting config
then needs no serial typed by hand.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass, field
from typing import Callable

import tomli_w

from gazetable.core.rig import Rig
from gazetable.drivers.discovery.listing import Listing, SerialPort, Webcam
from gazetable.drivers.discovery.oaks import Oak
from gazetable.drivers.discovery.rules import NamedDevice, write_rules
from gazetable.drivers.discovery.v4l2 import choose_mode
from gazetable.service.config import Config

logger = logging.getLogger(__name__)

EVENTBOX = "eventbox"
OAK_SIZE = (640, 400)
FPS = 30.0
Ask = Callable[[str, list[str]], int | None]  # question, choices -> index chosen (None: skip)


class AssignError(ValueError):
    """An ``--assign`` entry that names no found device or an unknown sensor."""


def udev_name(sensor_id: str) -> str:
    return "gazetable-" + sensor_id.replace("_", "-")


@dataclass(slots=True)
class Assignment:
    webcams: dict[str, Webcam] = field(default_factory=dict)
    oaks: dict[str, Oak] = field(default_factory=dict)
    eventbox: SerialPort | None = None
    notes: list[str] = field(default_factory=list)


def _webcam_matches(w: Webcam, key: str) -> bool:
    return key in (w.serial, w.port_path, w.node, w.by_id, w.by_path) and bool(key)


def parse_assign(text: str) -> dict[str, str]:
    out = {}
    for part in filter(None, (p.strip() for p in text.split(","))):
        sensor, sep, key = part.partition("=")
        if not sep or not sensor.strip() or not key.strip():
            raise AssignError(f"--assign: {part!r} is not SENSOR=DEVICE")
        out[sensor.strip()] = key.strip()
    return out


def assign(listing: Listing, rig: Rig, *, given: dict[str, str], ask: Ask | None) -> Assignment:
    """Devices for the rig's sensors: ``given`` first, then ``ask`` (a terminal) for the rest."""
    faces = [s.sensor_id for s in rig.by_role("face_cam")]
    depths = [s.sensor_id for s in rig.by_role("child_depth") + rig.by_role("table_depth")]
    unknown = sorted(set(given) - set(faces) - set(depths) - {EVENTBOX})
    if unknown:
        raise AssignError(f"--assign: unknown sensor(s) {unknown} (the rig has {faces + depths} and {EVENTBOX!r})")
    out = Assignment()
    cam_label = lambda w: f"{w.name}, {w.key or w.node} ({w.node})"  # noqa: E731
    out.webcams = _pick_each(faces, given, list(listing.webcams), _webcam_matches, ask, cam_label,
                             lambda sid: f"which webcam is {sid.replace('_', ' ')} (the camera on the child's "
                                         f"{sid.split('_')[-1]})?", "webcam", out.notes)
    out.oaks = _pick_each(depths, given, list(listing.oaks), lambda o, k: o.mxid == k, ask,
                          lambda o: f"{o.product or 'OAK'} {o.mxid}",
                          lambda sid: f"which OAK is {sid} ({rig.sensor(sid).role.replace('_', ' ')})?", "OAK", out.notes)
    out.eventbox = _pick(EVENTBOX, given, list(listing.serial_ports), lambda p, k: k in (p.device, p.serial) and bool(k),
                         ask, lambda p: f"{p.device} {p.description} serial {p.serial or '-'}",
                         "which serial port is the event box?", single_is_it=True)
    if out.eventbox is None:
        out.notes.append("event box: none assigned (trial markers then come from the API only; calibrate sync needs it)")
    return out


def _pick_each(sids: list[str], given: dict[str, str], free: list, matches: Callable, ask: Ask | None,
               label: Callable, question: Callable[[str], str], what: str, notes: list[str]) -> dict:
    """One device each for ``sids``, from ``free`` (taken devices leave it); a note for each left without."""
    found = len(free)
    out = {}
    for sid in sids:
        dev = _pick(sid, given, free, matches, ask, label, question(sid))
        if dev is None:
            notes.append(f"{sid}: no {what} assigned (found {found})")
            continue
        free.remove(dev)
        out[sid] = dev
    return out


def _pick(sid: str, given: dict[str, str], free: list, matches: Callable, ask: Ask | None, label: Callable,
          question: str, *, single_is_it: bool = False):  # noqa: ANN202 - a Webcam, an Oak or a SerialPort
    if sid in given:
        hit = [d for d in free if matches(d, given[sid])]
        if not hit:
            raise AssignError(f"--assign {sid}={given[sid]}: no such device among those found and not yet assigned "
                              f"({', '.join(label(d) for d in free) or 'none'})")
        return hit[0]
    if not free:
        return None
    if single_is_it and len(free) == 1:
        return free[0]
    if ask is None:
        return None
    k = ask(question, [label(d) for d in free])
    return None if k is None else free[k]


def config_toml(a: Assignment, rig: Rig, *, table_id: str, rig_path: str | None, data_dir: str | None,
                stable_names: bool = True) -> str:
    """A starting config for the assigned devices, validated by the service's own model."""
    doc: dict = {"table_id": table_id}
    if data_dir:
        doc["data_dir"] = data_dir
    if rig_path:
        doc["rig"] = rig_path
    devices = []
    for sid, cam in a.webcams.items():
        mode = choose_mode(list(cam.formats))
        if mode is None:
            a.notes.append(f"{sid}: {cam.name} lists no usable format; configured at 1280x720 {FPS:g} fps, check it "
                           "with `gazetable doctor`")
            w, h, fps = 1280, 720, FPS
        else:
            w, h, fps = mode.width, mode.height, mode.fps
            if mode.note:
                a.notes.append(f"{sid}: {mode.note}")
        devices.append({"kind": "webcam", "name": sid, "path": f"/dev/{udev_name(sid)}" if stable_names else cam.stable_path,
                        "streams": [{"sensor_id": sid, "role": "face_cam", "width": w, "height": h, "fps": fps}]})
    for sid, oak in a.oaks.items():
        role = rig.sensor(sid).role
        devices.append({"kind": "oak", "name": sid, "mxid": oak.mxid,
                        "streams": [{"sensor_id": sid, "role": role, "width": OAK_SIZE[0], "height": OAK_SIZE[1],
                                     "fps": FPS}]})
    if not devices:
        raise AssignError("no device assigned: nothing to configure (see `gazetable devices`)")
    doc["devices"] = devices
    if a.eventbox is not None:
        doc["eventbox"] = {"url": f"/dev/{udev_name(EVENTBOX)}" if stable_names and a.eventbox.serial
                           else a.eventbox.device}
    Config.model_validate(doc)  # the service's own checks, before anything is written
    head = "# gazetable config written by `gazetable devices config`; check: gazetable config check FILE\n"
    return head + "".join(f"# {n}\n" for n in a.notes) + tomli_w.dumps(doc)


def rules_for(a: Assignment, *, source: str) -> str:
    """udev rules naming the assigned webcams and event box."""
    named = [NamedDevice(udev_name(sid), "video4linux", "video", cam.vendor_id, cam.product_id, cam.serial,
                         cam.port_path if cam.by_port else "") for sid, cam in a.webcams.items()]
    box = a.eventbox
    if box is not None and box.vendor_id:
        if box.serial:
            named.append(NamedDevice(udev_name(EVENTBOX), "tty", "dialout", box.vendor_id, box.product_id, box.serial))
        else:
            a.notes.append(f"event box {box.device}: no USB serial, so no stable name; the config uses {box.device}")
    missing = [sid for sid, cam in a.webcams.items() if not cam.vendor_id or (cam.by_port and not cam.port_path)]
    if missing:
        raise AssignError(f"{', '.join(missing)}: udev knows no USB identity for it (udevadm missing?), so no rule "
                          "can name it")
    return write_rules(named, source=source)
