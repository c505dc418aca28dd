"""The end-to-end benchmark's subscriber: a process of its own that stamps every attention message.

``Subscriber`` starts ``python e2e_subscriber.py ENDPOINT KEY OUT``; the child connects to the
daemon's Zenoh endpoint (127.0.0.1, no scouting), stamps each sample with
``time.monotonic_ns()`` on arrival (one clock for every process on a Linux host) and, on
SIGTERM, writes the (t_ref_ns, recv_ns) rows to OUT (.npy).
"""

from __future__ import annotations

import os

os.environ["DEPTHAI_PROTOCOL"] = "usb"  # also run as a script of its own (the parent sets them too)
os.environ["DEPTHAI_TELEMETRY"] = "0"

import json  # noqa: E402
import signal  # noqa: E402
import subprocess  # noqa: E402
import sys  # noqa: E402
import threading  # noqa: E402
import time  # noqa: E402
from pathlib import Path  # noqa: E402
from typing import Any  # noqa: E402

import numpy as np  # noqa: E402


def subscriber_main(endpoint: str, key: str, out: Path) -> int:
    """Child process: stamp every sample on ``key`` on arrival; write them to ``out`` on SIGTERM."""
    import zenoh

    from gazetable.service.bus import client_config

    got: list[tuple[int, int]] = []
    done = threading.Event()
    signal.signal(signal.SIGTERM, lambda *_: done.set())

    def on(sample: Any) -> None:
        now = time.monotonic_ns()  # stamp first: parsing is not latency of the system under test
        try:
            got.append((int(json.loads(bytes(sample.payload.to_bytes()))["t_ns"]), now))
        except (ValueError, KeyError, TypeError):
            got.append((-1, now))
    with zenoh.open(client_config([endpoint])) as z:
        sub = z.declare_subscriber(key, on)
        print("ready", flush=True)
        done.wait()
        sub.undeclare()
    np.save(out, np.asarray(got, np.int64).reshape(-1, 2))
    return 0


class Subscriber:
    """The subscriber process; :meth:`stop` returns its (t_ref_ns, recv_ns) rows."""

    def __init__(self, endpoint: str, key: str, out: Path) -> None:
        self.out = out
        self.proc = subprocess.Popen([sys.executable, __file__, endpoint, key, str(out)], stdout=subprocess.PIPE,
                                     text=True)

    def wait_ready(self, timeout_s: float = 30.0) -> None:
        assert self.proc.stdout is not None
        t_end = time.monotonic() + timeout_s
        while time.monotonic() < t_end:
            line = self.proc.stdout.readline()
            if line.strip() == "ready":
                return
            if self.proc.poll() is not None:
                break
        raise RuntimeError(f"subscriber process did not become ready (exit {self.proc.poll()})")

    def stop(self) -> np.ndarray:
        self.proc.send_signal(signal.SIGTERM)
        self.proc.wait(timeout=15)
        if self.proc.stdout is not None:
            self.proc.stdout.close()
        return np.load(self.out) if self.out.is_file() else np.zeros((0, 2), np.int64)


if __name__ == "__main__":
    sys.exit(subscriber_main(sys.argv[1], sys.argv[2], Path(sys.argv[3])))
