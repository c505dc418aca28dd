"""The daemon on a replayed five-sensor session: FrameSets, stored samples, clean stops.

Everything is real: the replay driver decodes the recorded videos, capture threads and the
synchronizer run on their threads, the store writes a SQLite file, and the signal tests run
``gazetable replay`` as a separate process.
"""

from __future__ import annotations

import os
import signal
import sqlite3
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from gazetable.cli.compose import make_daemon, replay_config
from gazetable.core.types import FrameSet, GazeRay
from gazetable.service.config import Config
from gazetable.service.pipeline_spec import ANALYSIS, StageSpec
from gazetable.service.stage import FrameContext
from gazetable.service.store import open_store
from tests.procs import signal_thread

ALL = {"face_right", "face_centre", "face_left", "oak_child", "oak_table"}


class SpotGaze:
    """Stands in for the gaze stage: a ray toward the bright square seen by face_centre."""

    name = "spot_gaze"

    def __init__(self) -> None:
        self.sensors_seen: list[set[str]] = []

    def process(self, frameset: FrameSet, ctx: FrameContext) -> None:
        self.sensors_seen.append(set(frameset.frames))
        f = frameset.frames.get("face_centre")
        if f is None:
            return
        lum = f.image[..., 0].astype(np.int16) + f.image[..., 2]
        v, u = np.unravel_index(int(np.argmax(lum)), lum.shape)
        d = np.array([1.0, (u - 640) / 1000.0, -(v - 360) / 1000.0])
        d /= np.linalg.norm(d)
        ctx.gaze = GazeRay(frameset.t_ref_ns, (-650.0, 0.0, 300.0), tuple(float(x) for x in d), 0.9, "face_centre")

    def close(self) -> None:
        pass


def test_daemon_ten_seconds_on_replay(five_sensor_session, tmp_path):
    cfg = replay_config(Config(data_dir=tmp_path / "data"), five_sensor_session, realtime=True, loop=True)
    spot = SpotGaze()
    daemon = make_daemon(cfg, before=[StageSpec(spot, ANALYSIS, writes=("gaze",))])
    code = daemon.run(duration_s=10.0)
    assert code == 0
    status = daemon.status()
    # 10 s at 30 fps is 300 FrameSets; the bounds leave room for a machine shared by other jobs
    # (late decoding makes sensors miss their tick, which is the synchronizer doing its job).
    assert daemon.framesets >= 150, status["sync"]
    complete = sum(s == ALL for s in spot.sensors_seen)
    assert complete >= 10 and complete == daemon.complete_framesets, status["sync"]
    assert status["sync"]["bad_frames"] == 0 and status["stages"]["store"]["errors"] == 0
    assert not [t for t in daemon.threads() if t.is_alive()]
    with open_store(tmp_path / "data", readonly=True) as store:
        (session,) = store.list_sessions()
        assert session["state"] == "finished" and "ran for" in session["stop_reason"]
        n = store.count("gaze_samples", session["id"])
        assert n == sum("face_centre" in s for s in spot.sensors_seen) and n >= 100
        rays = store.gaze_samples(session["id"])
        assert np.allclose(np.linalg.norm(np.array([r.direction for r in rays]), axis=1), 1.0)
        assert store.session(session["id"])["rig"]["version"] == 1


class AlwaysGaze:
    """A gaze ray on every FrameSet, whichever sensors it holds (fills the store steadily)."""

    name = "always_gaze"

    def process(self, frameset: FrameSet, ctx: FrameContext) -> None:
        ctx.gaze = GazeRay(frameset.t_ref_ns, (-650.0, 0.0, 300.0), (1.0, 0.0, 0.0), 0.5, "face_centre")

    def close(self) -> None:
        pass


def test_store_full_stops_daemon_with_message(five_sensor_session, tmp_path):
    data = tmp_path / "data"
    open_store(data).close()
    pages = sqlite3.connect(data / "gazetable.db").execute("PRAGMA page_count").fetchone()[0]
    store = open_store(data, max_page_count=pages + 3, commit_interval_s=0.1)
    cfg = replay_config(Config(data_dir=data), five_sensor_session, realtime=False, loop=True)
    daemon = make_daemon(cfg, store=store, before=[StageSpec(AlwaysGaze(), ANALYSIS, writes=("gaze",))])
    t0 = time.monotonic()
    code = daemon.run(duration_s=60.0)
    assert code == 1 and time.monotonic() - t0 < 60.0
    assert "disk is full" in daemon.stop_reason
    with open_store(data, readonly=True) as r:
        (s,) = r.list_sessions()
        assert s["state"] == "interrupted" and "disk is full" in s["stop_reason"]


def _spawn(session: Path, data: Path, *extra: str) -> subprocess.Popen:
    env = dict(os.environ, GAZETABLE_DATA_DIR=str(data), PYTHONUNBUFFERED="1")
    return subprocess.Popen([sys.executable, "-m", "gazetable", "replay", str(session), "--loop", "--no-analysis", *extra],
                            env=env, stderr=subprocess.PIPE, text=True)


def _wait_for(proc: subprocess.Popen, needle: str, timeout_s: float = 30.0) -> list[str]:
    lines: list[str] = []
    end = time.monotonic() + timeout_s
    while time.monotonic() < end:
        line = proc.stderr.readline()
        if not line:
            break
        lines.append(line)
        if needle in line:
            return lines
    raise AssertionError(f"{needle!r} not seen in: {''.join(lines)}")


# to_thread: the kernel may hand a process-directed signal to any thread; Python then runs the
# handler only when the main thread next runs bytecode. A main thread in one long wait (as before
# 2026-12-20: until --seconds ran out, forever under systemd) never did: tgkill aims it at another.
@pytest.mark.parametrize("sig,to_thread", [(signal.SIGTERM, False), (signal.SIGINT, False), (signal.SIGTERM, True)],
                         ids=["SIGTERM", "SIGINT", "SIGTERM-to-another-thread"])
def test_signal_stops_within_two_seconds(five_sensor_session, tmp_path, sig, to_thread):
    data = tmp_path / "data"
    proc = _spawn(five_sensor_session, data)
    try:
        _wait_for(proc, "daemon running")
        time.sleep(1.0)
        if sig == signal.SIGTERM and not to_thread:  # a second daemon on the same data directory is refused
            second = _spawn(five_sensor_session, data)
            out = second.communicate(timeout=60)[1]
            assert second.returncode == 2 and f"in use by process {proc.pid}" in out, out
        t0 = time.monotonic()
        if to_thread:
            signal_thread(proc.pid, sig)
        else:
            proc.send_signal(sig)
        rest = proc.communicate(timeout=30)[1]
        elapsed = time.monotonic() - t0
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    assert proc.returncode == 0, rest
    assert elapsed < 6.0, f"stop took {elapsed:.2f} s (limit 2 s, 3x margin)"
    assert "still running" not in rest and f"signal {sig.name}" in rest
    assert "exit_guard" not in rest  # an orderly stop: the guard never had to end the process
    with open_store(data, readonly=True) as r:
        (s,) = r.list_sessions()
        assert s["state"] == "finished"


def test_replay_end_finishes_the_session(five_sensor_session, tmp_path):
    cfg = replay_config(Config(data_dir=tmp_path / "data"), five_sensor_session, realtime=False, loop=False)
    spot = SpotGaze()
    daemon = make_daemon(cfg, before=[StageSpec(spot, ANALYSIS, writes=("gaze",))])
    assert daemon.run(duration_s=60.0) == 0
    assert daemon.stop_reason == "every device reached its end"
    # 60 recorded instants; a loaded machine delivers some late (listed missing), never none.
    assert daemon.framesets >= 55 and daemon.complete_framesets >= 10, daemon.status()["sync"]
    with open_store(tmp_path / "data", readonly=True) as store:
        (s,) = store.list_sessions()
        assert s["state"] == "finished" and store.count("gaze_samples", s["id"]) >= 10


def test_stop_order_is_reverse_of_start(five_sensor_session, tmp_path):
    seen: dict[str, object] = {}

    class Probe:
        name = "probe"

        def process(self, frameset: FrameSet, ctx: FrameContext) -> None:
            pass

        def close(self) -> None:  # stages close after every capture thread and the loop joined
            seen["alive"] = [t.name for t in daemon.threads() if t.is_alive()]
            seen["state"] = store.session(daemon.session_id)["state"]  # the session ends after them

    cfg = replay_config(Config(data_dir=tmp_path / "data"), five_sensor_session, realtime=True, loop=True)
    store = open_store(tmp_path / "data")
    daemon = make_daemon(cfg, store=store, before=[StageSpec(Probe(), ANALYSIS)], close_store=False)
    daemon.start()
    time.sleep(1.0)
    t0 = time.monotonic()
    daemon.stop()
    assert time.monotonic() - t0 < 6.0
    assert seen == {"alive": [], "state": "running"}
    assert store.session(daemon.session_id)["state"] == "finished"
    store.close()
