"""A stop that cannot hang: once a stop is requested, the process is gone within a deadline.

systemd SIGKILLs a service that outlives ``TimeoutStopSec`` and says only that it timed out.
The guard fires first: it writes which shutdown step is stuck and every thread's stack (with
:mod:`faulthandler`, which takes no Python locks, so it works while the stuck thread holds the
logging lock; it runs on the guard's own thread, holding the GIL, so the frames it reads hold
still), then exits. A thread that holds the GIL and never lets go stops the guard too; then
systemd's SIGKILL is what is left.

Exit code: when every step finished (daemon stopped, session ended, store closed) and only the
interpreter's own teardown stalls (a library's threads or finalisers), the run's own code, since
nothing was lost; when a step itself is stuck, :data:`EXIT_STOP_HUNG`.
"""

from __future__ import annotations

import faulthandler
import os
import sys
import threading
from collections.abc import Callable
from typing import IO, Any

# Below the unit's TimeoutStopSec (30 s) so the dump reaches the journal before systemd's SIGKILL;
# an orderly stop takes well under a second (threads are joined within 2 s, the web within 5 s).
STOP_DEADLINE_S = 20.0
EXIT_STOP_HUNG = 70  # EX_SOFTWARE: a shutdown step never returned
TEARDOWN = "interpreter teardown"
_for_process = False  # set by the console entry point only: never ends a host process (tests)


def enable_for_process() -> None:
    """Let :func:`process_guard` hand out guards: called by ``gazetable``'s own entry point, so an
    in-process caller (a test's CliRunner) is never ended by one."""
    global _for_process
    _for_process = True


def process_guard(deadline_s: float = STOP_DEADLINE_S) -> "ExitGuard | None":
    """A guard for a service command run as the process itself, else ``None``."""
    return ExitGuard(deadline_s) if _for_process else None


class ExitGuard:
    """Times the shutdown from the stop request; names its steps; ends the process if it hangs.

    Args:
        deadline_s: seconds from :meth:`arm` to the forced exit.
        stream: where the report and the stacks go (needs a file descriptor; default stderr).
        exit_fn: how to end the process (``os._exit``: no further cleanup can hang).
    """

    def __init__(self, deadline_s: float = STOP_DEADLINE_S, *, stream: IO[str] | None = None,
                 exit_fn: Callable[[int], Any] = os._exit) -> None:
        if deadline_s <= 0:
            raise ValueError(f"exit guard: deadline_s must be > 0, got {deadline_s}")
        self.deadline_s = float(deadline_s)
        self._stream = stream
        self._exit = exit_fn
        self._lock = threading.Lock()
        self._step = "stop requested"
        self._code: int | None = None
        self._armed = False
        self._cancel = threading.Event()
        self.fired = False

    # -- arming ------------------------------------------------------------------------------
    def watch(self, wait_for_stop: Callable[[], object]) -> "ExitGuard":
        """Arm as soon as ``wait_for_stop()`` returns (e.g. ``daemon.wait``), from a daemon thread."""
        def body() -> None:
            wait_for_stop()
            self.arm()
        threading.Thread(target=body, name="exit-guard-watch", daemon=True).start()
        return self

    def arm(self) -> None:
        """Start the countdown (once; later calls keep the first start)."""
        with self._lock:
            if self._armed:
                return
            self._armed = True
        threading.Thread(target=self._countdown, name="exit-guard", daemon=True).start()

    def cancel(self) -> None:
        """Stop the countdown (in-process callers that outlive the stop, e.g. tests)."""
        self._cancel.set()

    # -- progress ----------------------------------------------------------------------------
    def step(self, name: str) -> None:
        """The shutdown step now running (named in the report if it never returns)."""
        with self._lock:
            self._step = name

    def during(self, name: str, fn: Callable[[], object]) -> Callable[[], None]:
        """``fn`` wrapped so that calling it records ``name`` as the current step."""
        def run() -> None:
            self.step(name)
            fn()
        return run

    def finished(self, code: int) -> None:
        """Every step is done; if the process still has not exited at the deadline, exit ``code``."""
        with self._lock:
            self._code, self._step = int(code), TEARDOWN

    # -- firing ------------------------------------------------------------------------------
    def _countdown(self) -> None:
        if self._cancel.wait(self.deadline_s):
            return
        with self._lock:
            step, code = self._step, self._code
        self.fired = True
        stream = self._stream if self._stream is not None else sys.stderr
        if code is None:
            head = (f"ERROR gazetable.service.exit_guard: shutdown step '{step}' still running "
                    f"{self.deadline_s:.0f} s after the stop request; exiting {EXIT_STOP_HUNG}. Threads:")
            code = EXIT_STOP_HUNG
        else:
            head = (f"WARNING gazetable.service.exit_guard: every shutdown step finished, but the "
                    f"{TEARDOWN} had not ended {self.deadline_s:.0f} s after the stop request; "
                    f"exiting {code} (the run's own code). Threads:")
        try:
            stream.write(head + "\n")
            stream.flush()
            faulthandler.dump_traceback(file=stream, all_threads=True)
            stream.flush()
            sys.stdout.flush()
        except Exception:  # noqa: BLE001 - a closed stderr must not stop the exit
            pass
        self._exit(code)
