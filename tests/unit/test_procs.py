"""tests/procs.py with real child processes: found lines, early exit, the kill on the way out."""

from __future__ import annotations

import signal
import subprocess
import time

import pytest

from tests import procs

# 2.4 MB after the needle, then a file: it only gets written if someone drains the pipe.
CHATTY = ("import pathlib, sys, time\nprint('one'); print('ready', flush=True)\n"
          "for i in range(30000): print('x' * 80)\nsys.stdout.flush()\n"
          "pathlib.Path(sys.argv[1]).touch()\ntime.sleep(60)")


@pytest.mark.parametrize("drain", [True, False])
def test_read_until_returns_lines_up_to_needle_and_running_kills(tmp_path, drain: bool) -> None:
    done = tmp_path / "done"
    with procs.python_script(CHATTY, str(done), stdout=subprocess.PIPE, text=True) as proc:
        got = procs.read_until(proc, "ready", stream="stdout", timeout_s=20, keep_draining=drain)
        assert got == "one\nready\n"
        deadline = time.monotonic() + (20 if drain else 2)
        while not done.exists() and time.monotonic() < deadline:
            time.sleep(0.05)
        assert done.exists() == drain  # without draining the child blocks on the full pipe
        assert proc.poll() is None
    assert proc.returncode == -signal.SIGKILL  # killed on the way out of the block


def test_read_until_fails_fast_when_the_child_exits_without_the_line() -> None:
    with procs.python_script("print('bye')", stdout=subprocess.PIPE, text=True) as proc:
        t0 = time.monotonic()
        with pytest.raises(AssertionError, match="'ready' not seen before it exited: bye"):
            procs.read_until(proc, "ready", stream="stdout", timeout_s=30)
        assert time.monotonic() - t0 < 10


def test_sigkill_stamps_and_reaps() -> None:
    with procs.python_script("import time; time.sleep(60)") as proc:
        before = time.monotonic_ns()
        killed_ns = procs.sigkill(proc)
        assert before <= killed_ns <= time.monotonic_ns()
        assert proc.returncode == -signal.SIGKILL


def test_stop_sends_sigterm_first() -> None:
    code = "import signal, sys, time\nsignal.signal(signal.SIGTERM, lambda *a: sys.exit(3))\nprint('up', flush=True)\ntime.sleep(60)"
    with procs.python_script(code, stdout=subprocess.PIPE, text=True) as proc:
        procs.read_until(proc, "up", stream="stdout", timeout_s=20)
        assert procs.stop(proc, timeout_s=10) == 3
