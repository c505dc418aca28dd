"""The composition root: command-line entry points that wire devices, stages, store and web."""

import os

# depthai must never broadcast or send telemetry (DEVELOPERS.md): set before any import of it.
os.environ["DEPTHAI_PROTOCOL"] = "usb"
os.environ["DEPTHAI_TELEMETRY"] = "0"
# MediaPipe's C++ side logs every graph start at INFO/WARNING to stderr; keep the journal readable.
os.environ.setdefault("GLOG_minloglevel", "2")
os.environ.setdefault("TF_CPP_MIN_LOG_LEVEL", "2")
