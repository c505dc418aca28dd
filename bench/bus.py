"""Bus latency: attention at 30 Hz plus episodes, to a subscriber in another process.

Latency is receive time minus publish time, both ``time.monotonic_ns()`` (one clock for all
processes on a machine); the subscriber (``gazetable listen``) stamps on arrival, in Zenoh's
callback. Each message is split into stages: serialise (``to_dict`` + JSON, timed again on the
same messages after the run so the run is not disturbed), the publish call (serialise + put),
and wire + delivery (publish return to the subscriber's callback: Zenoh tx thread, loopback
TCP, rx thread, GIL). Baselines in the same process: the same traffic to a second Zenoh session
in this process, and raw UDP datagrams to another process (the OS floor of one cross-process
wake-up on this machine, whatever the load). A secondary run repeats the headline with both
processes at SCHED_FIFO (``chrt``) when allowed, to show how much of the tail is scheduling.
The clinic link, measured in the same run: the same traffic to a Zenoh subscriber in another
process over mutual TLS (clinic CA certificates, ``gazetable certs``) and over plain TCP, the
same script and endpoint shape for both, so ``tls_overhead_ratio`` is p99 TLS / p99 TCP.
Last line: {"p50_ms", "p99_ms", "lost"} of the headline (default scheduling) and
{"tls_p99_ms", "tcp_p99_ms", "tls_overhead_ratio"}.
"""

from __future__ import annotations

import os

os.environ["DEPTHAI_PROTOCOL"] = "usb"
os.environ["DEPTHAI_TELEMETRY"] = "0"

import argparse  # noqa: E402
import json  # noqa: E402
import logging  # noqa: E402
import resource  # noqa: E402
import shutil  # noqa: E402
import socket  # noqa: E402
import subprocess  # noqa: E402
import sys  # noqa: E402
import tempfile  # noqa: E402
import threading  # noqa: E402
import time  # noqa: E402
from dataclasses import dataclass  # noqa: E402
from pathlib import Path  # noqa: E402
from typing import Any  # noqa: E402

import numpy as np  # noqa: E402
import zenoh  # noqa: E402

from gazetable.core.types import AttentionEstimate, Episode  # noqa: E402
from gazetable.service.bus import BusConfig, TableBus, TlsFiles, client_config  # noqa: E402
from gazetable.service.bus.config import zenoh_config  # noqa: E402
from gazetable.service.bus.node import encode_payload  # noqa: E402

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))
from tests.procs import free_port  # noqa: E402

logger = logging.getLogger("bench.bus")
RATE_HZ = 30.0
EPISODE_EVERY = 30  # one episode per second of attention
RT_PRIORITY = 10
_POSTERIOR = {"cup": 0.7, "robot": 0.2, "elsewhere": 0.1}
_UDP_CHILD = """
import socket, sys, time
s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM); s.bind(("127.0.0.1", 0))
print(s.getsockname()[1], flush=True)
out = []
for _ in range(int(sys.argv[1])):
    d = s.recv(2048); out.append(f"{int(d[:19])} {time.monotonic_ns()}")
print("\\n".join(out), flush=True)
"""
# A Zenoh subscriber in another process: connects to argv[1] (with the certificate files of
# argv[2:5] when given), prints "ready", then "<t_ns> <rx_ns>" per message until argv[-1] arrived.
_LINK_CHILD = """
import json, sys, threading, time
import zenoh
from gazetable.service.bus import TlsFiles, client_config
ep, n = sys.argv[1], int(sys.argv[-1])
tls = TlsFiles(*sys.argv[2:5]) if len(sys.argv) == 6 else None
got, done = [], threading.Event()
def on(s):
    rx = time.monotonic_ns()
    d = json.loads(s.payload.to_bytes())
    got.append(f"{d['t_ns'] if 't_ns' in d else d['end_ns']} {rx}")
    if len(got) >= n:
        done.set()
with zenoh.open(client_config([ep], tls=tls)) as z:
    z.declare_subscriber("gazetable/bench/*", on)
    print("ready", flush=True)
    done.wait(float(n) / 30 + 60)
print("\\n".join(got), flush=True)
"""


@dataclass(slots=True)
class Sent:
    t_ns: int       # stamp in the message (publish start)
    done_ns: int    # publish call returned
    cpu_ns: int     # CPU of the calling thread in the publish call
    kind: str       # "attention" or "episodes"
    msg: AttentionEstimate | Episode


def _wait_until(wake_ns: int) -> None:
    while (now := time.monotonic_ns()) < wake_ns:
        time.sleep((wake_ns - now) / 1e9)  # one wake-up per message, as a 30 Hz pipeline


def _drive(bus: TableBus, n: int) -> list[Sent]:
    """Publish n attention (+ one episode a second) at 30 Hz."""
    sent: list[Sent] = []
    period_ns = int(1e9 / RATE_HZ)
    start = time.monotonic_ns()
    for i in range(n):
        _wait_until(start + i * period_ns)
        c, t = time.thread_time_ns(), time.monotonic_ns()
        est = AttentionEstimate(t, _POSTERIOR, "cup", 0.7, "face_centre", 0.9)
        bus.publish_attention(est)
        sent.append(Sent(t, time.monotonic_ns(), time.thread_time_ns() - c, "attention", est))
        if i % EPISODE_EVERY == EPISODE_EVERY - 1:
            c, t = time.thread_time_ns(), time.monotonic_ns()
            ep = Episode("fixation", "cup", t - 10**9, t, 1.0, 0.7)
            bus.publish_episode(ep)
            sent.append(Sent(t, time.monotonic_ns(), time.thread_time_ns() - c, "episodes", ep))
    return sent


def _pcts(values_ns: list[int] | np.ndarray) -> dict[str, float]:
    a = np.asarray(values_ns, float) / 1e6
    if a.size == 0:
        return {"p50_ms": float("nan"), "p99_ms": float("nan"), "max_ms": float("nan")}
    return {"p50_ms": float(np.percentile(a, 50)), "p99_ms": float(np.percentile(a, 99)),
            "max_ms": float(a.max())}


def _stats(sent: list[Sent], received: dict[int, int]) -> dict[str, Any]:
    got = [s for s in sent if s.t_ns in received]
    serialise = []
    for s in got:  # the same work the publish call did, timed apart from the run
        t0 = time.perf_counter_ns()
        encode_payload(s.msg.to_dict())
        serialise.append(time.perf_counter_ns() - t0)
    out: dict[str, Any] = {**_pcts([received[s.t_ns] - s.t_ns for s in got]),
                              "lost": len(sent) - len(got), "n": len(sent)}
    out["stages"] = {"serialise": _pcts(serialise),
                     "publish_call": _pcts([s.done_ns - s.t_ns for s in got]),
                     "publish_call_cpu": _pcts([s.cpu_ns for s in got]),
                     "wire_and_delivery": _pcts([received[s.t_ns] - s.done_ns for s in got])}
    out["by_kind"] = {k: _pcts([received[s.t_ns] - s.t_ns for s in got if s.kind == k])
                      for k in ("attention", "episodes")}
    return out


def _key_t(payload: dict[str, Any]) -> int:
    return int(payload["t_ns"] if "t_ns" in payload else payload["end_ns"])


def _bus_config(ep: str) -> BusConfig:
    return BusConfig(table_id="bench", listen=(ep,))


def run_baseline(n: int) -> dict[str, Any]:
    """Same traffic to a second Zenoh session in this process (no process boundary)."""
    ep = f"tcp/127.0.0.1:{free_port()}"
    received: dict[int, int] = {}
    lock = threading.Lock()

    def on_sample(s: zenoh.Sample) -> None:
        rx = time.monotonic_ns()
        with lock:
            received[_key_t(json.loads(s.payload.to_bytes()))] = rx

    with TableBus(_bus_config(ep)) as bus, \
            zenoh.open(client_config([ep], mode="peer")) as sub_sess:
        sub = sub_sess.declare_subscriber("gazetable/bench/*", on_sample)
        if not bus.wait_for_subscribers("attention", timeout_s=10):
            raise RuntimeError("baseline subscriber never matched")
        sent = _drive(bus, n)
        time.sleep(0.5)
        sub.undeclare()
    return _stats(sent, received)


def run_udp_floor(n: int) -> dict[str, float]:
    """Raw UDP datagrams at the same rate to a blocking recv in another Python process."""
    proc = subprocess.Popen([sys.executable, "-c", _UDP_CHILD, str(n)], stdout=subprocess.PIPE,
                            text=True)
    assert proc.stdout is not None
    port = int(proc.stdout.readline())
    pad = b" " * 180  # about an attention message
    sent: list[int] = []
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        period_ns = int(1e9 / RATE_HZ)
        start = time.monotonic_ns()
        for i in range(n):
            _wait_until(start + i * period_ns)
            t = time.monotonic_ns()
            s.sendto(b"%019d" % t + pad, ("127.0.0.1", port))
            sent.append(t)
    out, _ = proc.communicate(timeout=30)
    rx = dict(tuple(map(int, ln.split())) for ln in out.splitlines() if ln.strip())
    return {**_pcts([rx[t] - t for t in sent if t in rx]), "lost": len(sent) - len(rx)}


def _drive_process(bus: TableBus, cmd: list[str], n: int, *, ready_line: bool) -> tuple[list[Sent], str]:
    """Start the subscriber process ``cmd`` (which prints "ready" first when ``ready_line``),
    publish to it once it matched and return what was sent and its output."""
    proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.DEVNULL, text=True)
    try:
        assert proc.stdout is not None
        if (ready_line and proc.stdout.readline().strip() != "ready") or \
                not bus.wait_for_subscribers("attention", timeout_s=30):
            raise RuntimeError(f"subscriber process {cmd[-2:]} never matched")
        sent = _drive(bus, n)
        out, _ = proc.communicate(timeout=60)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    return sent, out


def run_remote(n: int, *, rt_priority: int = 0) -> dict[str, Any]:
    """The headline: ``gazetable listen`` in another process (under ``chrt`` if asked)."""
    ep = f"tcp/127.0.0.1:{free_port()}"
    n_msgs = n + n // EPISODE_EVERY
    cmd = [sys.executable, "-m", "gazetable", "listen", "gazetable/bench/*", "--connect", ep,
           "--json", "--count", str(n_msgs), "--timeout-s", str(n / RATE_HZ + 30)]
    if rt_priority:
        cmd = ["chrt", "-f", str(rt_priority), *cmd]
    cpu0, child0 = time.process_time(), resource.getrusage(resource.RUSAGE_CHILDREN)
    wall0 = time.monotonic()
    with TableBus(_bus_config(ep)) as bus:
        sent, out = _drive_process(bus, cmd, n, ready_line=False)
    child1 = resource.getrusage(resource.RUSAGE_CHILDREN)
    received = {}
    for line in out.splitlines():
        row = json.loads(line)
        received[_key_t(row["payload"])] = int(row["rx_ns"])
    res = _stats(sent, received)
    res["cpu_s"] = {"publisher": time.process_time() - cpu0,
                    "subscriber": (child1.ru_utime + child1.ru_stime
                                   - child0.ru_utime - child0.ru_stime),
                    "wall": time.monotonic() - wall0}
    return res


def _bench_certs(folder: Path) -> tuple[TlsFiles, TlsFiles]:
    """A clinic CA with the publishing table's certificate (serving 127.0.0.1) and a screen's."""
    from gazetable.service.clinic.certs import ClinicCA

    ca = ClinicCA(folder)
    ca.init()
    ca.issue("bench", role="table", hosts=("127.0.0.1",))
    ca.issue("screen", role="supervisor")
    return tuple(TlsFiles(ca=str(folder / "ca.pem"), cert=str(folder / f"{n}.pem"), key=str(folder / f"{n}.key"))
                 for n in ("bench", "screen"))  # type: ignore[return-value]


def run_link(n: int, *, tls: tuple[TlsFiles, TlsFiles] | None) -> dict[str, Any]:
    """The traffic to a subscriber process over mutual TLS (``tls``: publisher's, subscriber's
    files) or plain TCP (None)."""
    ep = f"{'tls' if tls else 'tcp'}/127.0.0.1:{free_port()}"
    n_msgs = n + n // EPISODE_EVERY
    pub_tls, sub_tls = tls if tls else (None, None)
    files = [sub_tls.ca, sub_tls.cert, sub_tls.key] if sub_tls else []
    with TableBus(BusConfig(table_id="bench", listen=(ep,), tls=pub_tls)) as bus:
        sent, out = _drive_process(bus, [sys.executable, "-c", _LINK_CHILD, ep, *files, str(n_msgs)], n,
                                   ready_line=True)
    received = dict(tuple(map(int, ln.split())) for ln in out.splitlines() if ln.strip())
    return _stats(sent, received)


def _rt_allowed(priority: int) -> bool:
    soft, _ = resource.getrlimit(resource.RLIMIT_RTPRIO)
    return shutil.which("chrt") is not None and (
        os.geteuid() == 0 or soft == resource.RLIM_INFINITY or soft >= priority)


def run_remote_rt(seconds: float, priority: int) -> dict[str, Any] | None:
    """The headline in a fresh process tree at SCHED_FIFO (Zenoh's runtime threads are made
    once per process, so this process's cannot be raised after the fact)."""
    if not _rt_allowed(priority):
        return None
    cmd = ["chrt", "-f", str(priority), sys.executable, __file__, "--remote-only",
           "--seconds", str(seconds), "--rt-priority", str(priority)]
    out = subprocess.run(cmd, capture_output=True, text=True, timeout=seconds + 90, check=True)
    return json.loads(out.stdout.splitlines()[-1])


def _line(name: str, r: dict[str, Any]) -> str:
    return (f"{name:<44} p50 {r['p50_ms']:.3f} ms, p99 {r['p99_ms']:.3f} ms, "
            f"max {r['max_ms']:.2f} ms, lost {r['lost']}")


def _zenoh_summary(ep: str) -> str:
    conf = zenoh_config(_bus_config(ep))
    keys = ("mode", "listen/endpoints", "scouting/multicast/enabled",
            "transport/unicast/lowlatency", "transport/unicast/qos/enabled",
            "transport/link/tx/queue/batching")
    return ", ".join(f"{k}={conf.get_json(k)}" for k in keys)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--quick", action="store_true", help="7 s per run instead of 60 s")
    ap.add_argument("--seconds", type=float, default=None, help="length of each run")
    ap.add_argument("--rt-priority", type=int, default=RT_PRIORITY,
                    help="SCHED_FIFO priority of the secondary run (0: skip it)")
    ap.add_argument("--remote-only", action="store_true", help=argparse.SUPPRESS)
    args = ap.parse_args()
    logging.basicConfig(level=logging.WARNING)
    seconds = args.seconds or (7.0 if args.quick else 60.0)
    n = int(RATE_HZ * seconds)
    if args.remote_only:  # the secondary run, re-executed under chrt by run_remote_rt
        print(json.dumps(run_remote(n, rt_priority=args.rt_priority)))
        return
    load0 = os.getloadavg()
    print(f"zenoh: {_zenoh_summary('tcp/127.0.0.1:<port>')}")
    print("publishers: attention express, DROP, REAL_TIME; episodes express, BLOCK, RELIABLE, "
          "INTERACTIVE_HIGH; subscriber: gazetable listen (callback)")
    base = run_baseline(n)
    udp = run_udp_floor(n)
    remote = run_remote(n)
    rt = run_remote_rt(seconds, args.rt_priority) if args.rt_priority > 0 else None
    with tempfile.TemporaryDirectory(prefix="gazetable-bench-certs-") as certs:
        tcp = run_link(n, tls=None)
        tls = run_link(n, tls=_bench_certs(Path(certs)))
    load1 = os.getloadavg()
    print(f"messages per run: {n} attention + {n // EPISODE_EVERY} episodes at {RATE_HZ:.0f} Hz; "
          f"load average {load0[0]:.2f} -> {load1[0]:.2f} ({os.cpu_count()} cores)")
    print(_line("floor: raw UDP to another process", udp))
    print(_line("baseline: Zenoh, in-process subscriber", base))
    print(_line("headline: Zenoh, other process (listen)", remote))
    for k, r in remote["by_kind"].items():
        print(f"  {k:<10} p50 {r['p50_ms']:.3f} ms, p99 {r['p99_ms']:.3f} ms, max {r['max_ms']:.2f} ms")
    for k, r in remote["stages"].items():
        print(f"  stage {k:<18} p50 {r['p50_ms']:.3f} ms, p99 {r['p99_ms']:.3f} ms")
    cpu = remote["cpu_s"]
    print(f"  CPU (process time incl. start-up and pacing): publisher {cpu['publisher']:.2f} s, "
          f"subscriber {cpu['subscriber']:.2f} s, over {cpu['wall']:.1f} s wall")
    if rt is not None:
        print(_line(f"secondary: both at SCHED_FIFO {args.rt_priority}", rt))
    else:
        print("secondary: SCHED_FIFO not allowed here (needs CAP_SYS_NICE or RLIMIT_RTPRIO)")
    print(_line("clinic link: plain TCP, subscriber process", tcp))
    print(_line("clinic link: mutual TLS, subscriber process", tls))
    tls_ratio = tls["p99_ms"] / tcp["p99_ms"]
    print(f"  TLS / TCP: p50 x{tls['p50_ms'] / tcp['p50_ms']:.2f}, p99 x{tls_ratio:.2f} (goal <= 1.5)")
    print(f"ratio headline / in-process baseline: p50 x{remote['p50_ms'] / base['p50_ms']:.2f}, "
          f"p99 x{remote['p99_ms'] / base['p99_ms']:.2f}; headline / UDP floor: "
          f"p99 x{remote['p99_ms'] / udp['p99_ms']:.2f}")
    print(json.dumps({"p50_ms": round(float(remote["p50_ms"]), 4),
                      "p99_ms": round(float(remote["p99_ms"]), 4),
                      "lost": int(remote["lost"]), "tls_p99_ms": round(float(tls["p99_ms"]), 4),
                      "tcp_p99_ms": round(float(tcp["p99_ms"]), 4), "tls_overhead_ratio": round(float(tls_ratio), 3)}))


if __name__ == "__main__":
    main()
