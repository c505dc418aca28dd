"""The composition root: command-line entry points that wire devices, stages, store and web."""

import os

# depthai must never broadcast or send telemetry (DEVELOPERS.md): set before any import of it.
os.environ["DEPTHAI_PROTOCOL"] = "usb"
os.environ["DEPTHAI_TELEMETRY"] = "0"
# MediaPipe's C++ side logs every graph start at INFO/WARNING to stderr; keep the journal readable.
os.environ.setdefault("GLOG_minloglevel", "2")
os.environ.setdefault("TF_CPP_MIN_LOG_LEVEL", "2")
# OpenBLAS spins up one thread per core for every small matrix product (a 3x3 rotation of a point
# cloud took 14 ms wall against 0.1 ms on one thread while the frame threads ran): the service's
# parallelism is its own threads, so BLAS stays single-threaded unless the operator says otherwise.
os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")
