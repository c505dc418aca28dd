"""Failed logins: a lockout per user name and a backoff per client address, both logged.

Per user name: ``user_failures`` wrong passwords within ``user_lockout_s`` lock that name until
the oldest of them ages out (the name need not exist: no account oracle). Per address: the
first ``free_failures`` within ``window_s`` cost nothing more; after them each attempt from that
address must wait ``backoff_base_s``, doubling per further failure up to ``backoff_max_s``,
after its last failure. A refused attempt is answered before the password is checked (no
argon2 work for a flood). A burst across many user names from one address is slowed without
locking anyone out: once the wait is over, a right password still logs in.
"""

from __future__ import annotations

import logging
import threading
import time
from dataclasses import dataclass, field

from gazetable.web.refusals import RefusalLog

logger = logging.getLogger(__name__)

MAX_TRACKED = 10_000


@dataclass(slots=True)
class _Failures:
    times_s: list[float] = field(default_factory=list)
    names: set[str] = field(default_factory=set)


class LoginLimits:
    """Thread-safe bookkeeping of failed logins by user name and by address."""

    def __init__(self, *, user_failures: int = 5, user_lockout_s: float = 60.0, free_failures: int = 10,
                 window_s: float = 300.0, backoff_base_s: float = 1.0, backoff_max_s: float = 60.0) -> None:
        self.user_failures = user_failures
        self.user_lockout_s = user_lockout_s
        self.free_failures = free_failures
        self.window_s = window_s
        self.backoff_base_s = backoff_base_s
        self.backoff_max_s = backoff_max_s
        self.refused = RefusalLog("login", verb="refused")
        self._users: dict[str, list[float]] = {}
        self._addresses: dict[str, _Failures] = {}
        self._lock = threading.Lock()

    def _recent(self, times_s: list[float], span_s: float, now: float) -> list[float]:
        return [t for t in times_s if now - t < span_s]

    def _address_wait_s(self, address: str, now: float) -> float:
        f = self._addresses.get(address)
        if f is None:
            return 0.0
        f.times_s = self._recent(f.times_s, self.window_s, now)
        excess = len(f.times_s) - self.free_failures
        if excess < 0:
            return 0.0
        wait = min(self.backoff_base_s * 2.0 ** excess, self.backoff_max_s)
        return max(0.0, f.times_s[-1] + wait - now)

    def retry_after_s(self, user: str, address: str) -> tuple[str, float] | None:
        """``(why, seconds)`` when this attempt must not be checked now, else ``None``."""
        now = time.monotonic()
        with self._lock:
            wait = self._address_wait_s(address, now)
            if wait > 0:
                reason = ("address backoff", wait)
            else:
                recent = self._users[user] = self._recent(self._users.get(user, []), self.user_lockout_s, now)
                if len(recent) < self.user_failures:
                    return None
                reason = ("user name locked", recent[0] + self.user_lockout_s - now)
        self.refused.refuse(address, reason[0], f"a login as {user!r}")
        return reason

    def failed(self, user: str, address: str) -> None:
        """A wrong password (or unknown name) for ``user`` from ``address``."""
        now = time.monotonic()
        with self._lock:
            if len(self._users) > MAX_TRACKED or len(self._addresses) > MAX_TRACKED:
                self._prune(now)
            users = self._users.setdefault(user, [])
            users.append(now)
            locked = len(self._recent(users, self.user_lockout_s, now)) == self.user_failures
            f = self._addresses.setdefault(address, _Failures())
            f.times_s = self._recent(f.times_s, self.window_s, now)
            if not f.times_s:
                f.names.clear()
            f.times_s.append(now)
            f.names.add(user)
            backoff = len(f.times_s) == self.free_failures
            names = len(f.names)
        logger.info("failed login for %r from %s", user, address)
        if locked:
            logger.warning("login: user name %r locked for %.0f s after %d failed logins (the last from %s)",
                           user, self.user_lockout_s, self.user_failures, address)
        if backoff:
            logger.warning("login: %d failed logins from %s within %.0f s (%d user name(s)): each further attempt "
                           "from there waits %.0f s after the last failure, doubling up to %.0f s", self.free_failures,
                           address, self.window_s, names, self.backoff_base_s, self.backoff_max_s)

    def succeeded(self, user: str) -> None:
        """A right password: that name's failures are forgiven (the address's age out by themselves)."""
        with self._lock:
            self._users.pop(user, None)

    def _prune(self, now: float) -> None:
        self._users = {k: v for k, v in self._users.items() if v and now - v[-1] < self.user_lockout_s}
        self._addresses = {k: v for k, v in self._addresses.items() if v.times_s and now - v.times_s[-1] < self.window_s}
