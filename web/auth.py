"""Login sessions and CSRF: one ASGI gate in front of every route, the dashboard proxy included.

A login sets two cookies: ``gt_session`` (HttpOnly, SameSite=Strict, the random session token)
and ``gt_csrf`` (readable by the page). The server keeps the CSRF token with the session
(synchronizer token): every state-changing request must send it back in ``X-CSRF-Token``.
WebSockets must carry the session cookie and an Origin of this host (no cross-site hijacking).
The gate is pure ASGI so HTTP and WebSocket paths share one check: no unauthenticated door.
"""

from __future__ import annotations

import hmac
import json
import logging
import secrets
import threading
import time
from dataclasses import dataclass
from http.cookies import SimpleCookie
from typing import Any, Awaitable, Callable
from urllib.parse import quote, urlsplit

from gazetable.web.refusals import RefusalLog

logger = logging.getLogger(__name__)

SESSION_COOKIE = "gt_session"
CSRF_COOKIE = "gt_csrf"
CSRF_HEADER = b"x-csrf-token"
SAFE_METHODS = frozenset({"GET", "HEAD", "OPTIONS"})
PUBLIC_PATHS = frozenset({"/login", "/health"})

Scope = dict[str, Any]
ASGIApp = Callable[[Scope, Callable[..., Awaitable[Any]], Callable[..., Awaitable[Any]]], Awaitable[None]]


@dataclass(slots=True)
class LoginSession:
    user: str
    csrf: str
    expires_s: float
    key: str | None = None


class SessionManager:
    """Server-side login sessions with an idle timeout.

    With ``login_key`` (``UserDB.login_key``: changes with the account's password, ``None``
    once the account is gone) a login ends as soon as its account's password changes or the
    account is removed, whichever process (API or CLI) did it.
    """

    def __init__(self, *, idle_timeout_s: float = 8 * 3600.0,
                 login_key: Callable[[str], str | None] | None = None) -> None:
        self.idle_timeout_s = idle_timeout_s
        self.login_key = login_key
        self._sessions: dict[str, LoginSession] = {}
        self._lock = threading.Lock()

    def _key(self, user: str) -> str | None:
        return self.login_key(user) if self.login_key is not None else None

    def create(self, user: str) -> tuple[str, str]:
        token, csrf = secrets.token_urlsafe(32), secrets.token_urlsafe(32)
        key = self._key(user)
        now = time.monotonic()
        with self._lock:
            for old in [k for k, s in self._sessions.items() if s.expires_s < now]:
                del self._sessions[old]
            self._sessions[token] = LoginSession(user, csrf, time.monotonic() + self.idle_timeout_s, key)
        return token, csrf

    def get(self, token: str | None, *, touch: bool = True) -> LoginSession | None:
        """The live login of ``token`` (``touch``: it counts as activity), else ``None``."""
        if not token:
            return None
        now = time.monotonic()
        with self._lock:
            s = self._sessions.get(token)
        if s is None:
            return None
        if s.expires_s < now or (self.login_key is not None and (s.key is None or self._key(s.user) != s.key)):
            self.drop(token)
            return None
        if touch:
            s.expires_s = now + self.idle_timeout_s
        return s

    def renew_key(self, token: str | None) -> None:
        """After the account's own password change: this login stays valid."""
        with self._lock:
            s = self._sessions.get(token or "")
        if s is not None:
            s.key = self._key(s.user)

    def drop(self, token: str | None) -> None:
        with self._lock:
            self._sessions.pop(token or "", None)

    def drop_user(self, user: str, *, keep: str | None = None) -> int:
        """End every login of ``user`` but the one with token ``keep``; returns how many ended."""
        with self._lock:
            gone = [k for k, s in self._sessions.items() if s.user == user and k != keep]
            for k in gone:
                del self._sessions[k]
        return len(gone)


def _cookies(scope: Scope) -> dict[str, str]:
    jar: dict[str, str] = {}
    for k, v in scope.get("headers", []):
        if k == b"cookie":
            c: SimpleCookie = SimpleCookie()
            try:
                c.load(v.decode("latin-1"))
            except Exception:  # a malformed cookie header is just no cookie
                continue
            jar.update({name: m.value for name, m in c.items()})
    return jar


def _header(scope: Scope, name: bytes) -> str | None:
    for k, v in scope.get("headers", []):
        if k == name:
            return v.decode("latin-1")
    return None


def _same_origin(scope: Scope) -> bool:
    origin = _header(scope, b"origin")
    if origin is None:  # non-browser clients send no Origin; the cookie is still required
        return True
    host = _header(scope, b"host") or ""
    return urlsplit(origin).netloc == host


class AuthGate:
    """ASGI middleware: public paths pass; everything else needs a session (and CSRF if unsafe)."""

    def __init__(self, app: ASGIApp, *, sessions: SessionManager,
                 public_paths: frozenset[str] = PUBLIC_PATHS, refusals: RefusalLog | None = None) -> None:
        self.app = app
        self.sessions = sessions
        self.public_paths = public_paths
        self.refusals = refusals or RefusalLog("web")

    async def __call__(self, scope: Scope, receive: Callable[..., Awaitable[Any]],
                       send: Callable[..., Awaitable[Any]]) -> None:
        kind = scope.get("type")
        if kind not in ("http", "websocket"):
            await self.app(scope, receive, send)
            return
        path = scope.get("path", "")
        if path in self.public_paths:
            await self.app(scope, receive, send)
            return
        session = self.sessions.get(_cookies(scope).get(SESSION_COOKIE))
        if kind == "websocket":
            if session is None or not _same_origin(scope):
                peer = (scope.get("client") or ("?",))[0]
                self.refusals.refuse(peer, "no login" if session is None else "cross-origin",
                                     f"a WebSocket to {path}")
                await send({"type": "websocket.close", "code": 4401})
                return
        else:
            if session is None:
                await self._deny_http(scope, send, 401, "login required: POST /login first")
                return
            if scope.get("method", "GET") not in SAFE_METHODS:
                sent = _header(scope, CSRF_HEADER) or ""
                if not hmac.compare_digest(sent.encode(), session.csrf.encode()):
                    await self._deny_http(scope, send, 403,
                                          "CSRF token missing or wrong: send the gt_csrf cookie's value "
                                          "in the X-CSRF-Token header")
                    return
        scope.setdefault("state", {}).update(user=session.user, login=_cookies(scope).get(SESSION_COOKIE))
        await self.app(scope, receive, send)

    @staticmethod
    async def _deny_http(scope: Scope, send: Callable[..., Awaitable[Any]], status: int, detail: str) -> None:
        accept = _header(scope, b"accept") or ""
        if status == 401 and scope.get("method") == "GET" and "text/html" in accept:
            # A browser gets the login page, then comes back here.
            target = scope.get("path", "/")
            await send({"type": "http.response.start", "status": 303,
                        "headers": [(b"location", f"/login?next={quote(target)}".encode())]})
            await send({"type": "http.response.body", "body": b""})
            return
        body = json.dumps({"detail": detail}).encode()
        await send({"type": "http.response.start", "status": status,
                    "headers": [(b"content-type", b"application/json"),
                                (b"content-length", str(len(body)).encode())]})
        await send({"type": "http.response.body", "body": body})
