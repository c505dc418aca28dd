"""Bus latency: attention at 30 Hz plus episodes, to a subscriber in another process.

Latency is receive time minus publish time, both ``time.monotonic_ns()`` (one clock for all
processes on a machine); the subscriber stamps on arrival, in Zenoh's callback. Baseline: the
same traffic to a second Zenoh session in this process over the same loopback TCP link, so the
ratio shows what the process boundary costs. Last line: {"p50_ms", "p99_ms", "lost"}.
"""

from __future__ import annotations

import os

os.environ["DEPTHAI_PROTOCOL"] = "usb"
os.environ["DEPTHAI_TELEMETRY"] = "0"

import argparse  # noqa: E402
import json  # noqa: E402
import logging  # noqa: E402
import socket  # noqa: E402
import subprocess  # noqa: E402
import sys  # noqa: E402
import threading  # noqa: E402
import time  # noqa: E402

import numpy as np  # noqa: E402
import zenoh  # noqa: E402

from gazetable.core.types import AttentionEstimate, Episode  # noqa: E402
from gazetable.service.bus import BusConfig, TableBus, client_config  # noqa: E402

logger = logging.getLogger("bench.bus")
RATE_HZ = 30.0
EPISODE_EVERY = 30  # one episode per second of attention


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def _drive(bus: TableBus, n: int) -> dict[int, int]:
    """Publish n attention (+ episodes) at 30 Hz; returns publish time by message id."""
    sent: dict[int, int] = {}
    period_ns = int(1e9 / RATE_HZ)
    start = time.monotonic_ns()
    post = {"cup": 0.7, "robot": 0.2, "elsewhere": 0.1}
    for i in range(n):
        wake = start + i * period_ns
        while (now := time.monotonic_ns()) < wake:
            time.sleep(min(0.002, (wake - now) / 1e9))
        t = time.monotonic_ns()
        bus.publish_attention(AttentionEstimate(t, post, "cup", 0.7, "face_centre", 0.9))
        sent[t] = t
        if i % EPISODE_EVERY == EPISODE_EVERY - 1:
            t = time.monotonic_ns()
            bus.publish_episode(Episode("fixation", "cup", t - 10**9, t, 1.0, 0.7))
            sent[t] = t
    return sent


def _stats(sent: dict[int, int], received: dict[int, int]) -> dict[str, float]:
    lat = np.array([received[t] - t for t in sent if t in received], float) / 1e6
    if lat.size == 0:
        return {"p50_ms": float("nan"), "p99_ms": float("nan"), "lost": len(sent)}
    return {"p50_ms": float(np.percentile(lat, 50)), "p99_ms": float(np.percentile(lat, 99)),
            "lost": int(len(sent) - lat.size)}


def _key_t(payload: dict) -> int:
    return int(payload["t_ns"] if "t_ns" in payload else payload["end_ns"])


def run_baseline(n: int) -> dict[str, float]:
    port = _free_port()
    ep = f"tcp/127.0.0.1:{port}"
    received: dict[int, int] = {}
    lock = threading.Lock()

    def on_sample(s: zenoh.Sample) -> None:
        rx = time.monotonic_ns()
        with lock:
            received[_key_t(json.loads(s.payload.to_bytes()))] = rx

    with TableBus(BusConfig(table_id="bench", listen=(ep,))) as bus, \
            zenoh.open(client_config([ep], mode="peer")) as sub_sess:
        sub = sub_sess.declare_subscriber("gazetable/bench/*", on_sample)
        if not bus.wait_for_subscribers("attention", timeout_s=10):
            raise RuntimeError("baseline subscriber never matched")
        sent = _drive(bus, n)
        time.sleep(0.5)
        sub.undeclare()
    return _stats(sent, received)


def run_remote(n: int) -> dict[str, float]:
    port = _free_port()
    ep = f"tcp/127.0.0.1:{port}"
    n_msgs = n + n // EPISODE_EVERY
    with TableBus(BusConfig(table_id="bench", listen=(ep,))) as bus:
        proc = subprocess.Popen(
            [sys.executable, "-m", "gazetable", "listen", "gazetable/bench/*", "--connect", ep,
             "--json", "--count", str(n_msgs), "--timeout-s", str(n / RATE_HZ + 30)],
            stdout=subprocess.PIPE, stderr=subprocess.DEVNULL, text=True)
        if not bus.wait_for_subscribers("attention", timeout_s=30):
            proc.kill()
            raise RuntimeError("subscriber process never matched")
        sent = _drive(bus, n)
        out, _ = proc.communicate(timeout=60)
    received = {}
    for line in out.splitlines():
        row = json.loads(line)
        received[_key_t(row["payload"])] = int(row["rx_ns"])
    return _stats(sent, received)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--quick", action="store_true", help="10 s per run instead of 60 s")
    args = ap.parse_args()
    logging.basicConfig(level=logging.WARNING)
    n = int(RATE_HZ * (10 if args.quick else 60))
    base = run_baseline(n)
    remote = run_remote(n)
    print(f"messages per run: {n} attention + {n // EPISODE_EVERY} episodes at {RATE_HZ:.0f} Hz")
    print(f"baseline (in-process subscriber, loopback TCP): p50 {base['p50_ms']:.3f} ms, "
          f"p99 {base['p99_ms']:.3f} ms, lost {base['lost']}")
    print(f"other process (gazetable listen):             p50 {remote['p50_ms']:.3f} ms, "
          f"p99 {remote['p99_ms']:.3f} ms, lost {remote['lost']}")
    print(f"ratio other-process / baseline: p50 x{remote['p50_ms'] / base['p50_ms']:.2f}, "
          f"p99 x{remote['p99_ms'] / base['p99_ms']:.2f}")
    print(json.dumps({"p50_ms": round(remote["p50_ms"], 4), "p99_ms": round(remote["p99_ms"], 4),
                      "lost": int(remote["lost"])}))


if __name__ == "__main__":
    main()
