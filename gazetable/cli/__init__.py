"""The composition root: command-line entry points that wire devices, stages, store and web."""

import os

# depthai must never broadcast or send telemetry (DEVELOPERS.md): set before any import of it.
os.environ.setdefault("DEPTHAI_PROTOCOL", "usb")
os.environ.setdefault("DEPTHAI_TELEMETRY", "0")
