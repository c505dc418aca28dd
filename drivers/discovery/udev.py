"""udev's view of a device node: ``udevadm info --query=property --name=NODE`` parsed.

The output is one ``KEY=VALUE`` per line. USB identity comes from the ``ID_USB_*`` keys (systemd
252 and later) or the older ``ID_*`` ones; ``DEVLINKS`` holds the node's stable links
(``/dev/v4l/by-id/...``, ``/dev/v4l/by-path/...``) separated by spaces.
"""

from __future__ import annotations

import logging
import os
import shutil
import subprocess
from dataclasses import dataclass
from pathlib import Path
from typing import Callable, Mapping

logger = logging.getLogger(__name__)

Runner = Callable[[list[str]], tuple[int, str]]  # argv -> (exit code, stdout + stderr)


def run_tool(argv: list[str], *, timeout_s: float = 10.0) -> tuple[int, str]:
    """Run a system tool; (127, reason) when it is not installed or hangs."""
    if shutil.which(argv[0]) is None:
        return 127, f"{argv[0]} not found"
    try:
        p = subprocess.run(argv, capture_output=True, text=True, timeout=timeout_s, check=False)
    except (OSError, subprocess.TimeoutExpired) as exc:
        return 127, f"{argv[0]}: {exc}"
    return p.returncode, p.stdout + p.stderr


def parse_properties(text: str) -> dict[str, str]:
    """``KEY=VALUE`` lines into a dict (blank or malformed lines are skipped)."""
    out = {}
    for line in text.splitlines():
        key, sep, value = line.strip().partition("=")
        if sep and key and key.replace("_", "").isalnum():
            out[key] = value
    return out


@dataclass(frozen=True, slots=True)
class UsbIdentity:
    """A device's USB identity as udev names it (empty strings where udev has none)."""

    vendor_id: str
    product_id: str
    vendor: str
    model: str
    serial: str
    port_path: str  # ID_PATH: the physical port, e.g. pci-0000:00:14.0-usb-0:1.2:1.0
    links: tuple[str, ...]


def usb_identity(props: Mapping[str, str]) -> UsbIdentity:
    def get(*keys: str) -> str:
        return next((props[k] for k in keys if props.get(k)), "")
    return UsbIdentity(get("ID_USB_VENDOR_ID", "ID_VENDOR_ID"), get("ID_USB_MODEL_ID", "ID_MODEL_ID"),
                       get("ID_USB_VENDOR", "ID_VENDOR").replace("_", " "),
                       get("ID_USB_MODEL", "ID_MODEL", "ID_V4L_PRODUCT").replace("_", " "),
                       get("ID_USB_SERIAL_SHORT", "ID_SERIAL_SHORT"), get("ID_PATH"),
                       tuple(props.get("DEVLINKS", "").split()))


def node_properties(node: str, *, run: Runner = run_tool) -> dict[str, str] | None:
    """udev's properties of ``node``; None when udevadm is missing or does not know the node."""
    code, out = run(["udevadm", "info", "--query=property", f"--name={node}"])
    if code != 0:
        logger.debug("udevadm info %s: %s", node, out.strip())
        return None
    return parse_properties(out)


def serial_for_path(path: str, *, run: Runner = run_tool) -> str:
    """The USB serial of the device behind ``path`` (a node or a link to one); "" if unknown."""
    node = os.path.realpath(path) if Path(path).exists() else path
    props = node_properties(node, run=run)
    return usb_identity(props).serial if props else ""
