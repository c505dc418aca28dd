"""Child processes for the fault tests and bench/faults.py: start one, watch its output for a
line, SIGKILL it at a known instant, and always reap it, whatever the test does in between.

Benches import this too (``sys.path`` gets the checkout's root), so it depends on nothing but
the standard library.
"""

from __future__ import annotations

import contextlib
import logging
import os
import signal
import socket
import subprocess
import sys
import threading
import time
from typing import IO, Any, Iterator, Sequence

logger = logging.getLogger(__name__)


def free_port() -> int:
    """A TCP port on 127.0.0.1 that was free a moment ago."""
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def child_env(**extra: str) -> dict[str, str]:
    """This environment, unbuffered (a child's lines arrive as written), plus ``extra``."""
    return dict(os.environ, PYTHONUNBUFFERED="1", **extra)


def kill_if_running(proc: subprocess.Popen[Any], *, timeout_s: float | None = 10.0) -> None:
    """SIGKILL ``proc`` unless it has exited, and reap it."""
    if proc.poll() is None:
        proc.kill()
        proc.wait(timeout_s)


@contextlib.contextmanager
def running(args: Sequence[str], *, reap_timeout_s: float | None = 10.0,
            **popen: Any) -> Iterator[subprocess.Popen[Any]]:
    """``subprocess.Popen(args, **popen)`` that is killed on the way out if still running (a
    failed assertion must not leave a daemon holding a port, a lock or a data directory)."""
    proc: subprocess.Popen[Any] = subprocess.Popen(list(args), **popen)
    try:
        yield proc
    finally:
        kill_if_running(proc, timeout_s=reap_timeout_s)


def python_script(code: str, *args: str, **popen: Any) -> contextlib.AbstractContextManager[
        subprocess.Popen[Any]]:
    """:func:`running` for ``python -c code args...`` with this interpreter."""
    return running([sys.executable, "-c", code, *args], **popen)


def sigkill(proc: subprocess.Popen[Any], *, timeout_s: float = 10.0) -> int:
    """SIGKILL ``proc`` now and reap it; returns ``time.monotonic_ns()`` at the kill."""
    killed_ns = time.monotonic_ns()
    proc.send_signal(signal.SIGKILL)
    proc.wait(timeout_s)
    return killed_ns


def stop(proc: subprocess.Popen[Any], *, timeout_s: float) -> int:
    """SIGTERM, then SIGKILL if it has not exited within ``timeout_s``; returns the exit code."""
    if proc.poll() is None:
        proc.send_signal(signal.SIGTERM)
        try:
            proc.wait(timeout_s)
        except subprocess.TimeoutExpired:
            logger.warning("pid %d ignored SIGTERM for %.0f s: killed", proc.pid, timeout_s)
            kill_if_running(proc)
    return int(proc.returncode)


def read_until(proc: subprocess.Popen[str], needle: str, *, timeout_s: float = 30.0,
               stream: str = "stderr", keep_draining: bool = False) -> str:
    """The lines of ``proc``'s ``stream`` up to the one holding ``needle``.

    A reader thread does the reading, so a silent child cannot hang the caller; the child's
    exit ends the wait early. ``keep_draining`` lets that thread go on reading (and dropping)
    the stream afterwards, so a chatty daemon never blocks on a full pipe.
    """
    pipe: IO[str] | None = getattr(proc, stream)
    if pipe is None:
        raise ValueError(f"{stream} of pid {proc.pid} is not a pipe")
    lines: list[str] = []
    found, ended = threading.Event(), threading.Event()

    def pump() -> None:
        for line in pipe:
            if not found.is_set():
                lines.append(line)
                if needle in line:
                    found.set()
                    if not keep_draining:
                        return
        ended.set()

    threading.Thread(target=pump, name=f"read-{proc.pid}", daemon=True).start()
    deadline = time.monotonic() + timeout_s
    while not found.is_set() and not ended.is_set() and time.monotonic() < deadline:
        found.wait(0.05)
    if not found.is_set():
        why = "before it exited" if ended.is_set() else f"in {timeout_s:.0f} s"
        raise AssertionError(f"{needle!r} not seen {why}: {''.join(lines)}")
    return "".join(lines)


class Output:
    """Every line of a child's stdout and stderr, gathered by reader threads (the pipes never fill),
    so a test can wait for a line and later search all that was said."""

    def __init__(self, proc: subprocess.Popen[str]) -> None:
        self.proc = proc
        self._lines: list[str] = []
        self._cond = threading.Condition()
        for name in ("stdout", "stderr"):
            pipe = getattr(proc, name)
            if pipe is not None:
                threading.Thread(target=self._pump, args=(pipe,), name=f"{name}-{proc.pid}", daemon=True).start()

    def _pump(self, pipe: IO[str]) -> None:
        for line in pipe:
            with self._cond:
                self._lines.append(line)
                self._cond.notify_all()

    def text(self) -> str:
        with self._cond:
            return "".join(self._lines)

    def wait_for(self, needle: str, *, timeout_s: float = 30.0, after: int = 0) -> str:
        """The first line holding ``needle`` (searching from character ``after`` of :meth:`text`)."""
        deadline = time.monotonic() + timeout_s
        with self._cond:
            while True:
                text = "".join(self._lines)
                at = text.find(needle, after)
                if at >= 0:
                    start = text.rfind("\n", 0, at) + 1
                    end = text.find("\n", at)
                    return text[start:end if end >= 0 else len(text)]
                left = deadline - time.monotonic()
                if left <= 0 or self.proc.poll() is not None:
                    why = "before it exited" if self.proc.poll() is not None else f"in {timeout_s:.0f} s"
                    raise AssertionError(f"{needle!r} not seen {why}: {text[-4000:]}")
                self._cond.wait(min(left, 0.2))


def stacks_of(pid: int) -> str:
    """Every thread's Python and native stack of a live process (py-spy from this venv), for a
    failure message; a note instead when py-spy is missing or cannot attach."""
    spy = os.path.join(os.path.dirname(sys.executable), "py-spy")
    if not os.path.exists(spy):
        return "(py-spy not installed: no stacks)"
    try:
        out = subprocess.run([spy, "dump", "--native", "--pid", str(pid)], capture_output=True, text=True,
                             timeout=60)
    except (OSError, subprocess.TimeoutExpired) as exc:
        return f"(py-spy dump failed: {exc})"
    return out.stdout + out.stderr


def communicate_or_diagnose(proc: subprocess.Popen[str], *, timeout_s: float, what: str) -> tuple[str, str]:
    """``proc.communicate(timeout=timeout_s)``; past it, the stacks of every thread and the output
    so far go into the AssertionError (after a SIGKILL), so a hang says where it hung."""
    try:
        return proc.communicate(timeout=timeout_s)
    except subprocess.TimeoutExpired:
        stacks = stacks_of(proc.pid)
        proc.kill()
        out, err = proc.communicate()
        raise AssertionError(f"{what}: pid {proc.pid} still running after {timeout_s:.0f} s; stacks:\n{stacks}\n"
                             f"stderr (last 6000 characters):\n{(err or '')[-6000:]}") from None


def signal_thread(pid: int, sig: int) -> int:
    """Send ``sig`` to one thread of process ``pid`` (the newest other than the main one), as the
    kernel may do with a process-directed signal; returns that thread's id. glibc's ``tgkill``."""
    import ctypes

    libc = ctypes.CDLL(None, use_errno=True)
    if not hasattr(libc, "tgkill"):
        raise OSError("this libc has no tgkill (glibc >= 2.30)")
    tids = sorted(int(t) for t in os.listdir(f"/proc/{pid}/task"))
    others = [t for t in tids if t != pid]
    if not others:
        raise OSError(f"pid {pid} has no thread besides its main one")
    tid = others[-1]
    if libc.tgkill(pid, tid, sig) != 0:
        raise OSError(ctypes.get_errno(), f"tgkill({pid}, {tid}, {sig}) failed")
    return tid
