"""Fault recovery figures (issue 9 item 2): reconnect time, stall detection time, samples lost to SIGKILL.

1. Reconnect: a synthetic 30 fps camera (:class:`FaultDevice`) behind a real
   :class:`CaptureThread` (the daemon's settings: stall 1 s, backoff capped at 1 s) is unplugged
   for 2 s (+ up to 0.3 s, seeded, so the backoff phase varies) again and again; the figure is
   the time from the device being back to its first frame reaching the sink (p50/p95).
   Baseline in this run: the same outages with the backoff capped at 0.05 s (retrying as fast
   as the first step), which shows what the 1 s cap costs in exchange for not hammering USB.
2. Stall detection: the same camera stops delivering without an error for 2.5 s; the figure is
   the time from its last frame to its health first reading ``stalled`` (polled every 5 ms).
   Baseline: the configured watchdog deadline (``stall_s`` = 1 s).
3. Samples lost after SIGKILL: a real daemon process (replay of a recorded five-sensor session
   at 30 fps, a stand-in gaze stage storing one sample per FrameSet, the real store) is
   SIGKILLed after a few seconds; the figure is the host time between the kill and the last
   stored sample (max over repeats). Baseline: the store's commit interval (rows in flight).
4. Stop on SIGTERM: the real ``gazetable replay`` process (the same session, looped, capture and
   store only) gets SIGTERM aimed at one of its threads other than the main one (``tgkill``, as
   the kernel may deliver a process-directed signal); the figure is SIGTERM to exit (p95).
   Baseline: SIGTERM to its main thread. The deadline is 2 s; before 2026-12-20 the first case
   waited until ``--seconds`` ran out (forever under systemd).

Last line: JSON with ``reconnect_s_p95``, ``stall_detect_s_p95``, ``samples_lost_s_after_kill``,
``sigterm_stop_s_p95`` (to another thread) and ``sigterm_main_stop_s_p95``.
"""

from __future__ import annotations

import os

os.environ["DEPTHAI_PROTOCOL"] = "usb"
os.environ["DEPTHAI_TELEMETRY"] = "0"

import argparse  # noqa: E402
import json  # noqa: E402
import logging  # noqa: E402
import signal  # noqa: E402
import subprocess  # noqa: E402
import sys  # noqa: E402
import tempfile  # noqa: E402
import threading  # noqa: E402
import time  # noqa: E402
from pathlib import Path  # noqa: E402

import numpy as np  # noqa: E402

from gazetable.core.rig import Rig, default_rig, load_rig  # noqa: E402
from gazetable.core.types import Frame  # noqa: E402
from gazetable.drivers.base import StreamInfo  # noqa: E402
from gazetable.drivers.capture import CaptureThread  # noqa: E402
from gazetable.drivers.fault import Fault, FaultDevice, write_synthetic_session  # noqa: E402
from gazetable.service.store import open_store  # noqa: E402
from gazetable.service.store.store import Store  # noqa: E402

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))
from tests import procs  # noqa: E402

logger = logging.getLogger(__name__)

CAM = StreamInfo("face_centre", "face_cam", 160, 120, 30.0)
STALL_S = 1.0  # the daemon's watchdog deadline
BACKOFF_MAX_S = 1.0
DAEMON = r"""
import sys
from pathlib import Path
from gazetable.cli.compose import make_daemon, replay_config
from gazetable.core.types import GazeRay
from gazetable.service.config import Config
from gazetable.service.pipeline_spec import ANALYSIS, StageSpec

class Gaze:  # one stored sample per FrameSet (perception is not what is measured)
    name = "gaze"
    def process(self, fs, ctx):
        ctx.gaze = GazeRay(fs.t_ref_ns, (-650.0, 0.0, 300.0), (1.0, 0.0, 0.0), 0.5, "face_centre")
    def close(self):
        pass

cfg = replay_config(Config(data_dir=Path(sys.argv[2])), Path(sys.argv[1]), realtime=True, loop=True)
d = make_daemon(cfg, before=[StageSpec(Gaze(), ANALYSIS, writes=("gaze",))])
d.start()
print("running", flush=True)
d.wait()
d.stop()
"""


class FirstFrames:
    """A sink that notes when frames arrive (host monotonic seconds)."""

    def __init__(self) -> None:
        self.times: list[float] = []
        self._lock = threading.Lock()

    def __call__(self, frame: Frame) -> None:
        with self._lock:
            self.times.append(time.monotonic())

    def first_after(self, t_s: float) -> float | None:
        with self._lock:
            later = [t for t in self.times if t >= t_s]
        return later[0] if later else None


def bench_reconnect(repeats: int, *, seed: int, backoff_max_s: float = BACKOFF_MAX_S) -> list[float]:
    """Reconnect times (s) after each return of the device."""
    rng = np.random.default_rng(seed)
    outages = 2.0 + rng.uniform(0.0, 0.3, size=repeats)
    gap_frames = 30  # 1 s of frames between outages
    faults, at = [], gap_frames
    for d in outages:
        faults.append(Fault("disconnect", at_frame=at, duration_s=float(d)))
        at += gap_frames
    dev = FaultDevice(streams=[CAM], faults=faults, device_id="bench-cam", seed=seed)
    sink = FirstFrames()
    cap = CaptureThread(dev, sink, stall_s=STALL_S, backoff_max_s=backoff_max_s)
    out: list[float] = []
    try:
        last_up = 0.0
        deadline = time.monotonic() + repeats * 6.0 + 5.0
        while len(out) < repeats and time.monotonic() < deadline:
            up = dev._down_until
            if up and up != last_up and time.monotonic() > up:
                t = sink.first_after(up)
                if t is not None:
                    out.append(t - up)
                    last_up = up
            time.sleep(0.005)
    finally:
        cap.stop()
    return out


def bench_stall(repeats: int, *, seed: int) -> list[float]:
    """Seconds from a camera's last frame to its health reading ``stalled``."""
    faults = [Fault("stall", at_frame=30 + 45 * k, duration_s=2.5) for k in range(repeats)]
    dev = FaultDevice(streams=[CAM], faults=faults, device_id="bench-stall", seed=seed)
    sink = FirstFrames()
    cap = CaptureThread(dev, sink, stall_s=STALL_S, backoff_max_s=BACKOFF_MAX_S)
    out: list[float] = []
    try:
        seen = 0.0
        deadline = time.monotonic() + repeats * 5.0 + 5.0
        while len(out) < repeats and time.monotonic() < deadline:
            began = dev._stall_until - 2.5 if dev._stall_until else 0.0
            if began and began != seen and cap.health()[CAM.sensor_id].state == "stalled":
                with sink._lock:
                    last = max(t for t in sink.times if t <= began + 0.05)
                out.append(time.monotonic() - last)
                seen = began
            time.sleep(0.005)
    finally:
        cap.stop()
    return out


def _session(tmp: Path, rig: Rig) -> Path:
    """A 2 s synthetic session of every rig sensor (160x100 at 30 fps) for the daemon processes."""
    streams = [StreamInfo(sid, s.role, 160, 100, 30.0, has_depth=s.has_depth) for sid, s in rig.sensors.items()]
    return write_synthetic_session(tmp / "s", streams=streams, duration_s=2.0, rig=rig)


def bench_kill(repeats: int, *, run_s: float, rig: Rig) -> list[float]:
    """Seconds of samples lost (kill time minus the last stored sample) per SIGKILL."""
    out = []
    with tempfile.TemporaryDirectory() as tmp:
        session = _session(Path(tmp), rig)
        for k in range(repeats):
            data = Path(tmp) / f"data{k}"
            with procs.python_script(DAEMON, str(session), str(data), stdout=subprocess.PIPE,
                                     stderr=subprocess.DEVNULL, text=True, env=procs.child_env(),
                                     reap_timeout_s=None) as proc:
                if proc.stdout.readline().strip() != "running":
                    raise RuntimeError("the daemon process did not start")
                time.sleep(run_s)
                killed_ns = procs.sigkill(proc)
            with open_store(data) as store:  # recovery marks the session interrupted
                (s,) = store.list_sessions()
                if s["state"] != "interrupted":
                    raise RuntimeError(f"session after SIGKILL is {s['state']!r}, not interrupted")
                arr = store.gaze_arrays(s["id"])
                out.append((killed_ns - int(arr["t_ns"].max())) / 1e9)
    return out


def bench_sigterm(repeats: int, *, rig: Rig, other_thread: bool) -> list[float]:
    """Seconds from SIGTERM (to a non-main thread, or to the main one) to the process's exit."""
    out = []
    with tempfile.TemporaryDirectory() as tmp:
        session = _session(Path(tmp), rig)
        for k in range(repeats):
            env = procs.child_env(GAZETABLE_DATA_DIR=str(Path(tmp) / f"data{k}"))
            cmd = [sys.executable, "-m", "gazetable", "replay", str(session), "--loop", "--no-analysis"]
            with procs.running(cmd, stderr=subprocess.PIPE, text=True, env=env) as proc:
                procs.read_until(proc, "daemon running", timeout_s=60, keep_draining=True)
                time.sleep(1.0)
                t0 = time.monotonic()
                if other_thread:
                    procs.signal_thread(proc.pid, signal.SIGTERM)
                else:
                    proc.send_signal(signal.SIGTERM)
                try:
                    proc.wait(60)
                except subprocess.TimeoutExpired:
                    raise RuntimeError(f"gazetable replay ignored SIGTERM for 60 s (other thread: {other_thread})")
                out.append(time.monotonic() - t0)
                if proc.returncode != 0:
                    raise RuntimeError(f"gazetable replay exited {proc.returncode} after SIGTERM")
    return out


def p95(xs: list[float]) -> float:
    return float(np.percentile(xs, 95)) if xs else float("nan")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--quick", action="store_true", help="fewer repeats (done in under 60 s)")
    ap.add_argument("--rig", type=Path, default=None, help="rig file (default: the embedded default rig)")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--scenario", default="synthetic", help="accepted for symmetry with the twin benches; "
                    "faults run on synthetic frames")
    args = ap.parse_args()
    logging.basicConfig(level=logging.ERROR, format="%(levelname)s %(name)s: %(message)s")
    rig = load_rig(args.rig) if args.rig else default_rig()
    n_rec, n_fast, n_stall, n_kill, run_s = (4, 2, 4, 1, 3.0) if args.quick else (20, 5, 20, 5, 5.0)

    rec = bench_reconnect(n_rec, seed=args.seed)
    fast = bench_reconnect(n_fast, seed=args.seed + 1, backoff_max_s=0.05)
    stall = bench_stall(n_stall, seed=args.seed)
    lost = bench_kill(n_kill, run_s=run_s, rig=rig)
    n_term = 1 if args.quick else 8
    term_other = bench_sigterm(n_term, rig=rig, other_thread=True)
    term_main = bench_sigterm(n_term, rig=rig, other_thread=False)
    commit_s = Store.__init__.__kwdefaults__["commit_interval_s"]

    print(f"reconnect after return : p50 {np.median(rec):.3f} s, p95 {p95(rec):.3f} s over {len(rec)} outages "
          f"of 2.0-2.3 s (deadline 2.0 s: {p95(rec) / 2.0:.2f}x of it)")
    print(f"  baseline backoff 0.05: p95 {p95(fast):.3f} s over {len(fast)}; 1 s cap costs "
          f"{p95(rec) / max(p95(fast), 1e-3):.1f}x")
    print(f"stall detection        : p50 {np.median(stall):.3f} s, p95 {p95(stall):.3f} s over {len(stall)} stalls "
          f"(watchdog deadline {STALL_S:.1f} s: {p95(stall) / STALL_S:.2f}x)")
    print(f"samples lost to SIGKILL: {', '.join(f'{x:.3f}' for x in lost)} s (max {max(lost):.3f} s; "
          f"commit interval {commit_s:.2f} s: {max(lost) / commit_s:.1f}x; goal <= 1 s)")
    print(f"stop on SIGTERM        : to another thread p95 {p95(term_other):.3f} s, to the main thread "
          f"p95 {p95(term_main):.3f} s over {n_term} each ({p95(term_other) / max(p95(term_main), 1e-3):.2f}x; "
          f"deadline 2.0 s)")
    print(json.dumps({"reconnect_s_p95": round(p95(rec), 3), "stall_detect_s_p95": round(p95(stall), 3),
                      "samples_lost_s_after_kill": round(max(lost), 3),
                      "sigterm_stop_s_p95": round(p95(term_other), 3),
                      "sigterm_main_stop_s_p95": round(p95(term_main), 3)}))


if __name__ == "__main__":
    main()
