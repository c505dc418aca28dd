"""udev rules for the table's devices, and a parser of udev's rule syntax to check them.

Each webcam gets a stable name (``/dev/gazetable-face-left``, ...) matched by its USB vendor,
product and serial, or, for a camera named by its port, by its ``ID_PATH``; the event box
(``/dev/gazetable-eventbox``) the same way on the tty subsystem; every OAK (vendor 03e7, before
and after it boots) is opened to the video group. The parser follows udev(7): comma-separated
``KEY[{attr}] OP "value"`` pairs, ``#`` comments, lines continued with ``\\``; it knows which
keys only match and which only assign. ``udevadm verify`` (systemd 253 and later) checks the
same file where it exists.
"""

from __future__ import annotations

import logging
import re
from dataclasses import dataclass

logger = logging.getLogger(__name__)

OAK_VENDOR_ID = "03e7"
MATCH_OPS = ("==", "!=")
ASSIGN_OPS = ("=", "+=", "-=", ":=")
MATCH_ONLY = {"ACTION", "DEVPATH", "KERNEL", "KERNELS", "SUBSYSTEM", "SUBSYSTEMS", "DRIVER", "DRIVERS", "ATTRS",
              "TAGS", "TEST", "PROGRAM", "RESULT", "CONST", "SYSCTL"}
ASSIGN_ONLY = {"OWNER", "GROUP", "MODE", "OPTIONS", "IMPORT", "RUN", "LABEL", "GOTO", "SECLABEL"}
BOTH = {"NAME", "SYMLINK", "ATTR", "ENV", "TAG"}
WITH_ATTR = {"ATTR", "ATTRS", "ENV", "SYSCTL", "CONST"}  # KEY{attribute} required
OPTIONAL_ATTR = {"TEST", "IMPORT", "RUN", "SECLABEL"}
_PAIR = re.compile(r'\s*(?P<key>[A-Z_]+)(?:\{(?P<attr>[^}]*)\})?\s*(?P<op>==|!=|\+=|-=|:=|=)\s*"(?P<value>(?:[^"\\]|\\.)*)"\s*')


class RuleError(ValueError):
    """A line that breaks udev's rule syntax (``line`` is 1-based)."""

    def __init__(self, line: int, message: str) -> None:
        super().__init__(f"line {line}: {message}")
        self.line = line


@dataclass(frozen=True, slots=True)
class RulePair:
    key: str
    attr: str | None
    op: str
    value: str


def parse_rules(text: str) -> list[list[RulePair]]:
    """Every rule of a rules file, each a list of key/operator/value pairs; :class:`RuleError` on bad syntax."""
    rules: list[list[RulePair]] = []
    logical, start = "", 0
    for no, raw in enumerate(text.splitlines() + [""], start=1):
        if logical == "":
            start = no
        stripped = raw.rstrip()
        if stripped.endswith("\\"):
            logical += stripped[:-1] + " "
            continue
        logical += stripped
        line, logical = logical.strip(), ""
        if not line or line.startswith("#"):
            continue
        rules.append(_parse_rule(line, start))
    return rules


def _parse_rule(line: str, no: int) -> list[RulePair]:
    pairs, pos = [], 0
    while pos < len(line):
        m = _PAIR.match(line, pos)
        if m is None:
            raise RuleError(no, f"expected KEY==\"value\" or KEY=\"value\" at {line[pos:pos + 30]!r}")
        key, attr, op = m["key"], m["attr"], m["op"]
        if key not in MATCH_ONLY | ASSIGN_ONLY | BOTH:
            raise RuleError(no, f"unknown key {key}")
        if (attr is not None) != (key in WITH_ATTR) and key not in OPTIONAL_ATTR:
            raise RuleError(no, f"{key} {'needs' if key in WITH_ATTR else 'takes no'} {{attribute}}")
        if op in MATCH_OPS and key in ASSIGN_ONLY or op in ASSIGN_OPS and key in MATCH_ONLY:
            raise RuleError(no, f"{key} cannot be used with {op}")
        pairs.append(RulePair(key, attr, op, m["value"]))
        pos = m.end()
        if pos < len(line):
            if line[pos] != ",":
                raise RuleError(no, f"expected ',' after {key} at {line[pos:pos + 30]!r}")
            pos += 1
    if not any(p.op in MATCH_OPS for p in pairs) or not any(p.op in ASSIGN_OPS for p in pairs):
        raise RuleError(no, "a rule needs at least one match and one assignment")
    return pairs


def _quote(v: str) -> str:
    if not re.fullmatch(r"[A-Za-z0-9_.:\-/+ ]*", v):
        raise ValueError(f"{v!r} is not safe inside a udev rule value")
    return f'"{v}"'


@dataclass(frozen=True, slots=True)
class NamedDevice:
    """One device's stable name: its USB identity and either its serial or its port path."""

    name: str  # e.g. gazetable-face-left
    subsystem: str  # video4linux or tty
    group: str
    vendor_id: str
    product_id: str
    serial: str = ""
    port_path: str = ""  # used instead of the serial when set


def write_rules(devices: list[NamedDevice], *, source: str) -> str:
    """The rules file text (checked with :func:`parse_rules` before it is returned)."""
    lines = [f"# gazetable: stable device names, written by `gazetable devices udev` from {source}.",
             "# Install: copy to /etc/udev/rules.d/99-gazetable.rules, then",
             "#   udevadm control --reload-rules && udevadm trigger"]
    for d in devices:
        ident = ([f"ENV{{ID_PATH}}=={_quote(d.port_path)}"] if d.port_path else [f"ATTRS{{serial}}=={_quote(d.serial)}"])
        match = [f"SUBSYSTEM=={_quote(d.subsystem)}", *([f"ATTR{{index}}==\"0\""] if d.subsystem == "video4linux" else []),
                 f"ATTRS{{idVendor}}=={_quote(d.vendor_id)}", f"ATTRS{{idProduct}}=={_quote(d.product_id)}", *ident]
        how = f"USB port {d.port_path}" if d.port_path else f"serial {d.serial}"
        lines += [f"# /dev/{d.name}: {d.vendor_id}:{d.product_id} by {how}",
                  ", ".join(match + [f"SYMLINK+={_quote(d.name)}", f"GROUP={_quote(d.group)}", 'MODE="0660"'])]
    lines += ["# Luxonis OAKs (before and after they boot): USB access for the video group; the config names them by MXID",
              f'SUBSYSTEM=="usb", ATTRS{{idVendor}}=="{OAK_VENDOR_ID}", GROUP="video", MODE="0660"']
    text = "\n".join(lines) + "\n"
    parse_rules(text)
    return text
