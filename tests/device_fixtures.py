"""The recorded device listings of ``tests/fixtures/devices`` (see its README) served as the tools
would print them, and the listing ``gazetable devices --json`` would make of them."""

from __future__ import annotations

import json
from pathlib import Path

from gazetable.drivers.discovery.listing import Listing, list_webcams, serial_port_from
from gazetable.drivers.discovery.oaks import oak_from

FIXTURES = Path(__file__).parent / "fixtures" / "devices"
NODES = [f"/dev/video{k}" for k in (0, 1, 2, 3, 4, 5, 6, 8)]


def recorded_tools(argv: list[str]) -> tuple[int, str]:
    """``udevadm`` and ``v4l2-ctl`` answering from the recordings (exit code, output)."""
    if argv[:2] == ["udevadm", "--version"]:
        return 0, "252\n"
    if argv[:2] == ["udevadm", "info"]:
        node = argv[-1].removeprefix("--name=")
        f = FIXTURES / "udev" / f"{Path(node).name}.txt"
        return (0, f.read_text()) if f.is_file() else (4, f"Unknown device \"{node}\": No such device\n")
    if argv[0] == "v4l2-ctl":
        f = FIXTURES / "v4l2" / f"{Path(argv[2]).name}.txt"
        text = f.read_text() if f.is_file() else f"Cannot open device {argv[2]}, exiting.\n"
        return (1 if text.startswith("Cannot open") else 0), text
    return 127, f"{argv[0]} not found"


def recorded_listing() -> Listing:
    webcams, problems = list_webcams(NODES, run=recorded_tools)
    oaks = [oak_from(o["info"], o["probe"], probe_error=o["probe_error"])
            for o in json.loads((FIXTURES / "oaks.json").read_text())]
    ports = [serial_port_from(p) for p in json.loads((FIXTURES / "serial_ports.json").read_text())]
    return Listing(webcams, oaks, ports, problems)
