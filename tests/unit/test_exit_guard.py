"""The exit guard: a stop that hangs ends the process on time, naming the stuck step with every
thread's stack. In-process checks inject the exit; the subprocess checks use the real os._exit."""

from __future__ import annotations

import subprocess
import sys
import textwrap
import threading
import time
from pathlib import Path

import pytest

from gazetable.service.exit_guard import EXIT_STOP_HUNG, ExitGuard, process_guard

DEADLINE_S = 0.5


class Exits:
    """Records the code the guard exits with."""

    def __init__(self) -> None:
        self.code: int | None = None
        self.called = threading.Event()

    def __call__(self, code: int) -> None:
        self.code = code
        self.called.set()


def test_a_stuck_step_is_named_with_the_stacks_and_exits_hung(tmp_path: Path) -> None:
    exits, out = Exits(), (tmp_path / "err.txt").open("w+")
    guard = ExitGuard(DEADLINE_S, stream=out, exit_fn=exits)
    guard.step("bus close")
    t0 = time.monotonic()
    guard.arm()
    assert exits.called.wait(3 * DEADLINE_S + 2)
    assert time.monotonic() - t0 >= DEADLINE_S - 0.05
    assert exits.code == EXIT_STOP_HUNG and guard.fired
    out.seek(0)
    text = out.read()
    assert "shutdown step 'bus close' still running" in text
    assert "test_a_stuck_step_is_named_with_the_stacks_and_exits_hung" in text  # this thread's stack


def test_a_stall_after_every_step_finished_exits_with_the_runs_code(tmp_path: Path) -> None:
    exits, out = Exits(), (tmp_path / "err.txt").open("w+")
    guard = ExitGuard(DEADLINE_S, stream=out, exit_fn=exits)
    guard.arm()
    guard.during("store close", lambda: None)()
    guard.finished(1)
    assert exits.called.wait(3 * DEADLINE_S + 2)
    assert exits.code == 1
    out.seek(0)
    assert "every shutdown step finished" in out.read()


def test_cancel_and_a_second_arm_keep_the_process(tmp_path: Path) -> None:
    exits = Exits()
    guard = ExitGuard(DEADLINE_S, stream=(tmp_path / "err.txt").open("w"), exit_fn=exits)
    guard.arm()
    guard.arm()  # the countdown runs from the first arm only, once
    guard.cancel()
    assert not exits.called.wait(DEADLINE_S + 0.5)
    with pytest.raises(ValueError, match="deadline_s"):
        ExitGuard(0.0)


def test_no_guard_for_an_in_process_caller() -> None:
    # The console entry point enables guards; a test's CliRunner must never be ended by one.
    assert process_guard() is None


def test_watch_arms_when_the_stop_is_requested(tmp_path: Path) -> None:
    exits, stop = Exits(), threading.Event()
    guard = ExitGuard(DEADLINE_S, stream=(tmp_path / "err.txt").open("w"), exit_fn=exits).watch(stop.wait)
    assert not exits.called.wait(DEADLINE_S + 0.3)  # not armed before the stop request
    stop.set()
    assert exits.called.wait(3 * DEADLINE_S + 2) and exits.code == EXIT_STOP_HUNG
    del guard


def _run(body: str) -> tuple[subprocess.CompletedProcess[str], float]:
    code = textwrap.dedent("""
        import threading
        from gazetable.service.exit_guard import ExitGuard
        guard = ExitGuard(%r)
    """ % DEADLINE_S) + textwrap.dedent(body)
    t0 = time.monotonic()
    proc = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60)
    return proc, time.monotonic() - t0


def test_a_process_stuck_in_a_step_is_gone_on_time() -> None:
    proc, took = _run("""
        def stuck_in_bus_close():
            threading.Event().wait()
        guard.step("bus close")
        guard.arm()
        stuck_in_bus_close()
    """)
    assert proc.returncode == EXIT_STOP_HUNG, proc.stderr
    assert "'bus close' still running" in proc.stderr and "stuck_in_bus_close" in proc.stderr
    assert took < 3 * DEADLINE_S + 10  # the interpreter's start-up is in it too


def test_a_process_whose_teardown_stalls_exits_with_its_own_code() -> None:
    # A non-daemon thread that never ends holds the interpreter's exit forever without the guard.
    proc, took = _run("""
        threading.Thread(target=threading.Event().wait, name="never-ends").start()
        guard.arm()
        guard.finished(0)
    """)
    assert proc.returncode == 0, proc.stderr
    assert "every shutdown step finished" in proc.stderr and "Thread 0x" in proc.stderr  # with the stacks
    assert took < 3 * DEADLINE_S + 10
