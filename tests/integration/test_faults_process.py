"""Process-level faults of the real daemon: SIGKILL and restart, garbage config and rig files, a
read-only or full data directory, and a hung stage silencing the systemd watchdog.

Daemons run as separate processes (``python -m gazetable`` or a small script around
``make_daemon``), on a small recorded session replayed in real time into a real SQLite store.
"""

from __future__ import annotations

import os
import resource
import shutil
import socket
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

import pytest

from gazetable.core.rig import default_rig
from gazetable.drivers.base import StreamInfo
from gazetable.drivers.fault import write_synthetic_session
from gazetable.service.config import Config
from gazetable.service.pipeline_spec import ANALYSIS, StageSpec
from gazetable.service.sdnotify import Notifier
from gazetable.service.store import open_store
from tests import procs

ROOT = Path(__file__).resolve().parents[2]
SITE = Path(sys.prefix) / "lib" / f"python{sys.version_info.major}.{sys.version_info.minor}" / "site-packages"
SYSTEM_PYTHON = Path(f"/usr/bin/python{sys.version_info.major}.{sys.version_info.minor}")

# A daemon whose stand-in gaze stage stores one sample per FrameSet (perception is not under test).
DAEMON = r"""
import logging, sys
from pathlib import Path
from gazetable.cli.compose import make_daemon, replay_config
from gazetable.core.types import GazeRay
from gazetable.service.config import Config
from gazetable.service.pipeline_spec import ANALYSIS, StageSpec

class Gaze:
    name = "gaze"
    def process(self, fs, ctx):
        ctx.gaze = GazeRay(fs.t_ref_ns, (-650.0, 0.0, 300.0), (1.0, 0.0, 0.0), 0.5, "face_centre")
    def close(self):
        pass

logging.basicConfig(level=logging.INFO, format="%(name)s: %(message)s")
cfg = replay_config(Config(data_dir=Path(sys.argv[2])), Path(sys.argv[1]), realtime=True, loop=True)
sys.exit(make_daemon(cfg, before=[StageSpec(Gaze(), ANALYSIS, writes=("gaze",))]).run())
"""


@pytest.fixture(scope="module")
def session() -> Path:
    """Five sensors at 160x100, 30 fps, in a world-readable folder (the unprivileged test reads it)."""
    root = Path(tempfile.mkdtemp(prefix="gazetable-faults-"))
    root.chmod(0o755)
    rig = default_rig()
    streams = [StreamInfo(sid, s.role, 160, 100, 30.0, has_depth=s.has_depth) for sid, s in rig.sensors.items()]
    path = write_synthetic_session(root / "s", streams=streams, duration_s=2.0, rig=rig)
    for p in [path, *path.rglob("*")]:
        p.chmod(0o755 if p.is_dir() else 0o644)
    yield path
    shutil.rmtree(root, ignore_errors=True)


def _env(data: Path, **extra: str) -> dict[str, str]:
    return procs.child_env(GAZETABLE_DATA_DIR=str(data), **extra)


def test_sigkill_mid_session_then_restart(session, tmp_path):
    data = tmp_path / "data"
    with procs.python_script(DAEMON, str(session), str(data), env=_env(data), stderr=subprocess.PIPE,
                             text=True) as proc:
        procs.read_until(proc, "daemon running")
        time.sleep(3.0)
        killed_ns = procs.sigkill(proc)
    # The restart: the real CLI on the same data directory (the kernel dropped the dead one's lock).
    with procs.running([sys.executable, "-m", "gazetable", "replay", str(session), "--loop", "--no-analysis",
                        "--seconds", "1.5"], env=_env(data), stderr=subprocess.PIPE, text=True) as again:
        out = again.communicate(timeout=60)[1]
    assert again.returncode == 0, out
    assert "left running by a crash; marked interrupted" in out
    with open_store(data, readonly=True) as store:
        first, second = sorted(store.list_sessions(), key=lambda s: s["id"])
        assert first["state"] == "interrupted" and second["state"] == "finished"
        arr = store.gaze_arrays(first["id"])
        lost_s = (killed_ns - int(arr["t_ns"].max())) / 1e9
        # Design: at most 1 s of samples in flight (batched commits); 3x margin on a loaded machine.
        assert 0.0 <= lost_s <= 3.0, f"{lost_s:.2f} s of samples lost"
        assert len(arr["t_ns"]) >= 30, len(arr["t_ns"])


@pytest.mark.parametrize("kind", ["config", "rig"])
def test_garbage_config_or_rig_refused_naming_file_and_field(tmp_path, kind):
    rig = tmp_path / "rig.toml"
    cfg = tmp_path / "gazetable.toml"
    if kind == "config":
        cfg.write_text('table_id = "table1"\n[web]\nport = "eighty"\n')
        want = [str(cfg), "web.port"]
    else:
        rig.write_text('version = 1\n[sensors.face_right]\nrole = "face_cam"\nwidth = "wide"\n')
        cfg.write_text(f'rig = "{rig}"\ndata_dir = "{tmp_path / "data"}"\n')
        want = [str(rig), "sensors.face_right.width"]
    r = subprocess.run([sys.executable, "-m", "gazetable", "run", "--config", str(cfg), "--seconds", "1"],
                       env=_env(tmp_path / "data"), capture_output=True, text=True, timeout=60)
    assert r.returncode == 2, r.stderr
    assert all(w in r.stderr for w in want), r.stderr
    assert "Traceback" not in r.stderr


def test_read_only_data_dir_as_unprivileged_user(session, tmp_path):
    if os.geteuid() != 0 or shutil.which("runuser") is None:
        pytest.skip("needs root and runuser to run the daemon as 'nobody' (root ignores permissions)")
    if not SYSTEM_PYTHON.exists():
        pytest.skip(f"{SYSTEM_PYTHON} missing: the venv's own python lives where 'nobody' cannot read")
    # The venv's interpreter sits under /root (unreadable to nobody); the system python of the same
    # minor version runs the venv's packages instead.
    probe = subprocess.run(["runuser", "-u", "nobody", "--", str(SYSTEM_PYTHON), "-c",
                            f"import site; site.addsitedir({str(SITE)!r}); import gazetable.service.store"],
                           capture_output=True, text=True, timeout=60)
    if probe.returncode != 0:  # e.g. the checkout sits in a 0700 folder (mktemp -d) nobody cannot enter
        pytest.skip(f"'nobody' cannot import gazetable from {ROOT}: {probe.stderr.strip().splitlines()[-1:]}")
    data = Path(tempfile.mkdtemp(prefix="gazetable-ro-"))
    try:
        data.chmod(0o755)  # owned by root: read-only for nobody
        boot = (f"import site, sys; site.addsitedir({str(SITE)!r}); from gazetable.cli.main import main; "
                f"sys.argv = ['gazetable', 'replay', {str(session)!r}, '--no-analysis', '--seconds', '2']; main()")
        r = subprocess.run(["runuser", "-u", "nobody", "--", str(SYSTEM_PYTHON), "-c", boot],
                           env=_env(data, HOME="/tmp"), capture_output=True, text=True, timeout=60)
    finally:
        shutil.rmtree(data, ignore_errors=True)
    assert r.returncode == 2, r.stderr
    assert f"data directory {data} is not writable" in r.stderr and "Permission denied" in r.stderr, r.stderr
    assert "Traceback" not in r.stderr


def test_full_disk_by_rlimit_fsize_stops_cleanly(session, tmp_path):
    data = tmp_path / "data"
    open_store(data).close()  # schema written; then the daemon may grow files by 64 KiB only
    limit = max(p.stat().st_size for p in data.iterdir()) + 64 * 1024

    def limit_files() -> None:
        resource.setrlimit(resource.RLIMIT_FSIZE, (limit, limit))
    with procs.python_script(DAEMON, str(session), str(data), env=_env(data), stderr=subprocess.PIPE,
                             text=True, preexec_fn=limit_files) as proc:
        out = proc.communicate(timeout=90)[1]
    assert proc.returncode == 1, out  # stopped by itself, not killed by SIGXFSZ
    # EFBIG reaches SQLite as an I/O error; the message says what to check
    assert "stop requested" in out and "cannot write" in out and "disk may be full" in out, out
    assert "Traceback" not in out and "still running" not in out
    with open_store(data, readonly=True) as store:
        (s,) = store.list_sessions()
        assert s["state"] in ("interrupted", "running"), s  # the next writable start marks a 'running' one
        assert store.count("gaze_samples", s["id"]) > 0


class Hang:
    """A stage that blocks inside ``process`` once ``hang`` is set, until ``release`` is set."""

    name = "hang"

    def __init__(self) -> None:
        self.hang, self.release, self.hung = threading.Event(), threading.Event(), threading.Event()

    def process(self, frameset, ctx) -> None:
        if self.hang.is_set():
            self.hung.set()
            self.release.wait(30)

    def close(self) -> None:
        pass


def test_hung_stage_stops_watchdog_pings(session, tmp_path, monkeypatch):
    path = str(tmp_path / "notify.sock")
    sock = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
    sock.bind(path)
    monkeypatch.setenv("WATCHDOG_USEC", "200000")  # systemd's WatchdogSec=0.2: a ping every 0.1 s
    stage = Hang()
    from gazetable.cli.compose import make_daemon, replay_config

    cfg = replay_config(Config(data_dir=tmp_path / "d"), session, realtime=True, loop=True)
    daemon = make_daemon(cfg, before=[StageSpec(stage, ANALYSIS)])
    daemon.notifier = Notifier(socket_path=path)

    def pings(seconds: float) -> list[str]:
        got, end = [], time.monotonic() + seconds
        while (left := end - time.monotonic()) > 0:
            sock.settimeout(left)
            try:
                got.append(sock.recv(4096).decode())
            except socket.timeout:
                break
        return got
    try:
        daemon.start()
        assert pings(2.0).count("WATCHDOG=1") >= 5
        stage.hang.set()
        assert stage.hung.wait(5)
        pings(0.3)  # a ping sent just before the stage blocked may still be queued
        silent = pings(2.0)
        assert "WATCHDOG=1" not in silent, silent  # systemd would restart the service now
        stage.release.set()
        stage.hang.clear()
        assert pings(2.0).count("WATCHDOG=1") >= 5  # and a released loop pings again
    finally:
        stage.release.set()
        daemon.stop()
        sock.close()
