"""Everything plugged in, as one :class:`Listing` (JSON for machines: ``gazetable devices --json``).

Webcams are the V4L2 capture nodes (``/dev/video*`` whose udev capabilities say ``capture``),
each with its USB identity, stable links and formats. A webcam is named by its
``/dev/v4l/by-id`` link when its serial is its own; two cameras sharing a serial (common with
cheap ones) or a camera without one get the same by-id link, so those are named by their USB
port (``/dev/v4l/by-path``, ``ID_PATH``), with a note that they must stay in that port.
"""

from __future__ import annotations

import glob
import logging
import re
from collections import Counter
from dataclasses import asdict, dataclass, field
from typing import Any

from gazetable.drivers.discovery.oaks import Oak, list_oaks
from gazetable.drivers.discovery.udev import Runner, node_properties, run_tool, usb_identity
from gazetable.drivers.discovery.v4l2 import FrameSize, VideoFormat, list_formats

logger = logging.getLogger(__name__)

SCHEMA = "gazetable.devices/1"


@dataclass(frozen=True, slots=True)
class Webcam:
    node: str
    name: str
    vendor_id: str
    product_id: str
    serial: str
    port_path: str
    by_id: str
    by_path: str
    formats: tuple[VideoFormat, ...]
    by_port: bool = False  # named by its USB port (no serial of its own)
    notes: tuple[str, ...] = ()

    @property
    def stable_path(self) -> str:
        """The path that finds this camera again after a reboot (by-id, or by-path when by_port)."""
        return (self.by_path if self.by_port else self.by_id) or self.by_path or self.node

    @property
    def key(self) -> str:
        """How ``--assign`` names it: its serial when that is its own, else its USB port."""
        return self.port_path if self.by_port else self.serial


@dataclass(frozen=True, slots=True)
class SerialPort:
    device: str
    serial: str
    vendor_id: str
    product_id: str
    description: str
    location: str


@dataclass(slots=True)
class Listing:
    webcams: list[Webcam] = field(default_factory=list)
    oaks: list[Oak] = field(default_factory=list)
    serial_ports: list[SerialPort] = field(default_factory=list)
    problems: list[str] = field(default_factory=list)

    def to_dict(self) -> dict[str, Any]:
        return {"schema": SCHEMA, "webcams": [asdict(w) for w in self.webcams], "oaks": [asdict(o) for o in self.oaks],
                "serial_ports": [asdict(p) for p in self.serial_ports], "problems": list(self.problems)}

    @classmethod
    def from_dict(cls, d: dict[str, Any], *, source: str = "<listing>") -> "Listing":
        if not isinstance(d, dict) or d.get("schema") != SCHEMA:
            raise ValueError(f"{source}: not a device listing (schema {SCHEMA}; `gazetable devices --json` writes one)")
        try:
            webcams = [Webcam(**{**w, "formats": tuple(
                VideoFormat(f["fourcc"], f["description"], tuple(FrameSize(**{**s, "rates_fps": tuple(s["rates_fps"])})
                                                             for s in f["sizes"])) for f in w["formats"]),
                "notes": tuple(w.get("notes", ()))}) for w in d.get("webcams", [])]
            oaks = [Oak(**{**o, "cameras": tuple(o.get("cameras", ())), "notes": tuple(o.get("notes", ()))})
                    for o in d.get("oaks", [])]
            ports = [SerialPort(**p) for p in d.get("serial_ports", [])]
        except (KeyError, TypeError) as exc:
            raise ValueError(f"{source}: malformed device listing ({exc})") from None
        return cls(webcams, oaks, ports, list(d.get("problems", [])))


def _node_order(node: str) -> int:
    m = re.search(r"(\d+)$", node)
    return int(m.group(1)) if m else 0


def webcam_from(node: str, props: dict[str, str], formats: list[VideoFormat], problem: str) -> Webcam:
    ident = usb_identity(props)
    by_id = next((p for p in ident.links if p.startswith("/dev/v4l/by-id/")), "")
    by_path = next((p for p in ident.links if p.startswith("/dev/v4l/by-path/")), "")
    name = " ".join(x for x in (ident.vendor, ident.model) if x) or node
    notes = (problem,) if problem else ()
    if formats and not any(f.fourcc == "MJPG" for f in formats):
        notes += ("offers no MJPG (uncompressed only: full size at 30 fps will not fit USB 2)",)
    return Webcam(node, name, ident.vendor_id, ident.product_id, ident.serial, ident.port_path, by_id, by_path,
                  tuple(formats), not ident.serial, notes + (() if ident.serial else (
                      "no USB serial number: named by its USB port; keep it plugged into that port",)))


def mark_shared_serials(webcams: list[Webcam]) -> list[Webcam]:
    """Cameras sharing a vendor, product and serial are named by their USB port instead."""
    seen = Counter((w.vendor_id, w.product_id, w.serial) for w in webcams if w.serial)
    out = []
    for w in webcams:
        k = (w.vendor_id, w.product_id, w.serial)
        if w.serial and seen[k] > 1:
            others = [o.node for o in webcams if (o.vendor_id, o.product_id, o.serial) == k and o is not w]
            w = Webcam(w.node, w.name, w.vendor_id, w.product_id, w.serial, w.port_path, w.by_id, w.by_path, w.formats,
                       True, w.notes + (f"serial {w.serial} shared with {', '.join(others)}: named by its USB port "
                                        f"({w.port_path}); keep it plugged into that port",))
        out.append(w)
    return out


def list_webcams(nodes: list[str] | None = None, *, run: Runner = run_tool) -> tuple[list[Webcam], list[str]]:
    """The capture nodes among ``nodes`` (default: every ``/dev/video*``) and listing-wide problems."""
    nodes = sorted(nodes if nodes is not None else glob.glob("/dev/video*"), key=_node_order)
    cams, problems = [], []
    for node in nodes:
        props = node_properties(node, run=run)
        if props is None:
            if run(["udevadm", "--version"])[0] == 127 and "udevadm not found" not in " ".join(problems):
                problems.append("udevadm not found: webcam serials and ports unknown (install udev)")
            props = {}
        elif ":capture:" not in props.get("ID_V4L_CAPABILITIES", ":capture:"):
            continue  # a UVC camera's metadata node
        formats, problem = list_formats(node, run=run)
        if problem.startswith("v4l2-ctl not found"):
            if problem not in problems:
                problems.append(problem)
            problem = ""
        cams.append(webcam_from(node, props, formats, problem))
    return mark_shared_serials(cams), problems


def serial_port_from(fields: dict[str, Any]) -> SerialPort:
    """A row from pyserial's ``ListPortInfo`` fields (device, serial_number, vid, pid, ...)."""
    vid, pid = fields.get("vid"), fields.get("pid")
    return SerialPort(str(fields["device"]), fields.get("serial_number") or "", f"{vid:04x}" if vid is not None else "",
                      f"{pid:04x}" if pid is not None else "", fields.get("description") or "",
                      fields.get("location") or "")


def list_serial_ports() -> list[SerialPort]:
    """USB serial ports (pyserial's list_ports; the event box is one of them)."""
    from serial.tools import list_ports

    return [serial_port_from(vars(p)) for p in sorted(list_ports.comports(), key=lambda p: p.device)
            if p.vid is not None]


def discover(*, run: Runner = run_tool, probe_oaks: bool = True) -> Listing:
    """Everything plugged into this machine now."""
    webcams, problems = list_webcams(run=run)
    oaks, oak_problems = list_oaks(probe=probe_oaks)
    return Listing(webcams, oaks, list_serial_ports(), problems + oak_problems)
