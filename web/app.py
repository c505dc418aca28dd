"""The FastAPI app factory: login, health, live state, and the routers for the rest.

``create_app`` is all the composition root calls; the app never starts a daemon or a device.
Live state comes from ``state_provider()`` (a dict like :class:`StateOut`), stored data from
the ``Store`` through :class:`~gazetable.web.storeview.StoreView`, and changes that the running
pipeline must see (session start/stop, markers, labels) go out through :class:`Controls`.
"""

from __future__ import annotations

import html
import logging
import math
from typing import Any, Callable
from urllib.parse import parse_qs, quote, urlsplit

from fastapi import FastAPI, HTTPException, Request
from fastapi.exceptions import RequestValidationError
from fastapi.responses import HTMLResponse, JSONResponse, RedirectResponse, Response
from starlette.concurrency import run_in_threadpool

from gazetable.core.rig import Rig
from gazetable.web import apidocs
from gazetable.web.auth import CSRF_COOKIE, SESSION_COOKIE, AuthGate, SessionManager
from gazetable.web.limits import LoginLimits
from gazetable.web.models import Controls, HealthResponse, LoginRequest, LoginResponse, PasswordChange, StateOut
from gazetable.web.refusals import RefusalLog
from gazetable.web.storeview import StoreView
from gazetable.web.upstream import Upstream
from gazetable.web.users import UserDB, UserError

logger = logging.getLogger(__name__)

StateProvider = Callable[[], dict[str, Any]]


_LOGIN_PAGE = """<!doctype html><html><head><meta charset="utf-8"><title>gazetable login</title>
<style>body{{font-family:sans-serif;max-width:22em;margin:4em auto}}input{{width:100%;margin:.3em 0;padding:.4em}}
.err{{color:#b00}}</style></head><body><h1>gazetable</h1><p class="err">{error}</p>
<form method="post" action="/login"><input type="hidden" name="next" value="{next}">
<label>User<input id="username" name="username" autocomplete="username" required></label>
<label>Password<input id="password" name="password" type="password" autocomplete="current-password" required></label>
<button id="login" type="submit">Log in</button></form></body></html>"""


def _safe_next(target: str) -> str:
    """Only same-site relative paths: no open redirect through ``next``."""
    parts = urlsplit(target)
    # Browsers read "/\\host" like "//host": refuse backslashes as well as other origins.
    if parts.scheme or parts.netloc or not target.startswith("/") or target.startswith("//") or "\\" in target:
        return "/dashboard/"
    return target


def create_app(*, store: Any, state_provider: StateProvider, upstream: Upstream | None, users: UserDB,
               rig: Rig, controls: Controls | None = None, sessions: SessionManager | None = None,
               limits: LoginLimits | None = None, cookie_secure: bool = False, recordings_dir: str | None = None,
               title: str = "gazetable") -> FastAPI:
    """Build the API.

    Args:
        store: the service's ``Store`` (service/store); wrapped in a StoreView.
        state_provider: returns the live state dict (see StateOut); called per request.
        upstream: the dashboard's viser server and its secret (``Dashboard.upstream``), or None.
        users: therapist accounts.
        rig: the rig in use (calibration status, report geometry).
        controls: hooks into the running pipeline.
        sessions: login sessions (a fresh manager by default).
        limits: the failed-login lockout per user name and backoff per address (defaults by default).
        cookie_secure: set the Secure flag (behind an HTTPS terminator).
        recordings_dir: where session recordings live (erasure removes a child's folders there).

    Returns:
        The app; its login gate (pure ASGI middleware) covers HTTP and WebSocket routes alike.
    """
    from gazetable.web import admin, doctor_routes, pages, proxy, routes  # late: they import models from here

    sessions = sessions or SessionManager(login_key=users.login_key)
    limits = limits or LoginLimits()
    # docs_url/redoc_url off: FastAPI's pages load from a CDN; apidocs serves them locally.
    app = FastAPI(title=title, version="1", docs_url=None, redoc_url=None,
                  description="gazetable REST API. Log in with POST /login; send "
                  "the returned csrf_token as X-CSRF-Token on every change.")
    apidocs.mount_api_docs(app, title=title)
    app.state.view = StoreView(store, recordings_dir=recordings_dir)
    app.state.state_provider = state_provider
    app.state.controls = controls or Controls()
    app.state.users = users
    app.state.rig = rig
    app.state.sessions = sessions
    app.state.limits = limits

    @app.exception_handler(RequestValidationError)
    async def _validation(_: Request, exc: RequestValidationError) -> JSONResponse:
        # Only where and what: never echo the input back (it may be a password).
        errors = [{"loc": [str(p) for p in e.get("loc", ())], "msg": str(e.get("msg", "")), "type": str(e.get("type", ""))}
                  for e in exc.errors()]
        msgs = ["%s: %s" % (".".join(p for p in e["loc"] if p != "body") or "body", e["msg"]) for e in errors]
        return JSONResponse(status_code=422, content={"detail": "; ".join(msgs), "errors": errors})

    @app.get("/health", response_model=HealthResponse, tags=["system"])
    def health() -> HealthResponse:
        """Liveness probe (no login): overall status, each sensor's state, the stages that raised
        (degraded while a sensor is not ok or a stage raised within the last 10 s)."""
        try:
            state = state_provider()
        except Exception:  # the probe must answer even when the pipeline is broken
            logger.exception("state provider failed")
            return HealthResponse(status="degraded")
        sensors = {k: str(v.get("state", "unknown")) for k, v in (state.get("health") or {}).items()}
        faults = state.get("stage_faults") or {}
        ok = all(s == "ok" for s in sensors.values()) and not any(f.get("recent") for f in faults.values())
        return HealthResponse(status="ok" if ok else "degraded", sensors=sensors,
                              stages={k: int(f.get("errors", 0)) for k, f in faults.items()})

    @app.get("/login", response_class=HTMLResponse, include_in_schema=False)
    def login_page(next: str = "/dashboard/", error: str = "") -> HTMLResponse:
        return HTMLResponse(_LOGIN_PAGE.format(error=html.escape(error), next=html.escape(_safe_next(next))))

    @app.post("/login", response_model=LoginResponse, tags=["auth"],
              responses={401: {"description": "wrong user or password"}})
    async def login(request: Request) -> Response:
        """Log in with JSON ``{"username", "password"}`` (API) or the HTML form (browser)."""
        is_form = request.headers.get("content-type", "").startswith("application/x-www-form-urlencoded")
        if is_form:
            # A plain urlencoded form: parsed here, so python-multipart is not needed.
            form = {k: v[0] for k, v in parse_qs((await request.body()).decode("utf-8", "replace")).items()}
            try:
                creds = LoginRequest(username=form.get("username", ""), password=form.get("password", ""))
            except ValueError:
                return RedirectResponse("/login?error=enter+user+and+password", status_code=303)
            target = _safe_next(form.get("next", "/dashboard/"))
        else:
            try:
                creds = LoginRequest.model_validate_json(await request.body())
            except ValueError as exc:
                raise RequestValidationError(getattr(exc, "errors", lambda: [{"loc": ("body",), "msg": str(exc)}])())
            target = ""
        address = request.client.host if request.client else "?"
        wait = limits.retry_after_s(creds.username, address)
        if wait is not None:
            why = (f"too many failed logins from this address; try again in {math.ceil(wait[1])} s"
                   if wait[0] == "address backoff" else
                   f"too many failed logins for this user name; try again in {math.ceil(wait[1])} s")
            if is_form:
                return RedirectResponse(f"/login?error={quote(why)}&next={quote(target)}", status_code=303)
            raise HTTPException(status_code=429, detail=why, headers={"Retry-After": str(math.ceil(wait[1]))})
        # argon2 takes ~0.1 s of CPU on purpose: off the event loop, so the dashboard keeps streaming.
        if not await run_in_threadpool(users.verify, creds.username, creds.password):
            limits.failed(creds.username, address)
            if is_form:
                return RedirectResponse(f"/login?error=wrong+user+or+password&next={quote(target)}", status_code=303)
            raise HTTPException(status_code=401, detail="wrong user or password")
        limits.succeeded(creds.username)
        token, csrf = sessions.create(creds.username)
        resp: Response = (RedirectResponse(target, status_code=303) if is_form
                          else JSONResponse(LoginResponse(user=creds.username, csrf_token=csrf,
                                                          must_change_password=users.is_one_time(creds.username))
                                            .model_dump()))
        resp.set_cookie(SESSION_COOKIE, token, httponly=True, samesite="strict", secure=cookie_secure, path="/")
        resp.set_cookie(CSRF_COOKIE, csrf, httponly=False, samesite="strict", secure=cookie_secure, path="/")
        return resp

    @app.post("/logout", tags=["auth"])
    def logout(request: Request) -> Response:
        sessions.drop(request.cookies.get(SESSION_COOKIE))
        resp = JSONResponse({"detail": "logged out"})
        resp.delete_cookie(SESSION_COOKIE, path="/")
        resp.delete_cookie(CSRF_COOKIE, path="/")
        return resp

    @app.get("/me", tags=["auth"])
    def me(request: Request) -> dict[str, str]:
        user = request.scope["state"]["user"]
        return {"user": user, "role": users.role(user) or ""}

    @app.post("/me/password", tags=["auth"],
              responses={403: {"description": "wrong current password"}, 429: {"description": "too many tries"}})
    def change_password(request: Request, body: PasswordChange) -> dict[str, str]:
        """Replace the password (the first-run one-time password especially); every other login
        of this account ends."""
        user = request.scope["state"]["user"]
        address = request.client.host if request.client else "?"
        wait = limits.retry_after_s(user, address)
        if wait is not None:
            raise HTTPException(status_code=429, detail=f"too many wrong passwords; try again in {math.ceil(wait[1])} s",
                                headers={"Retry-After": str(math.ceil(wait[1]))})
        if not users.verify(user, body.current):
            limits.failed(user, address)
            raise HTTPException(status_code=403, detail="current: wrong password")
        try:
            users.set_password(user, body.new)
        except UserError as exc:
            raise HTTPException(status_code=422, detail=f"new: {exc}") from None
        token = request.cookies.get(SESSION_COOKIE)
        sessions.renew_key(token)
        ended = sessions.drop_user(user, keep=token)
        logger.info("password of %s changed; %d other login(s) ended", user, ended)
        return {"detail": f"password changed; {ended} other login(s) ended"}

    @app.get("/state", response_model=StateOut, tags=["live"])
    def state() -> StateOut:
        """The live state: session, tracking camera and why, MAP target, health, objects."""
        state = state_provider()  # the daemon's status carries more than the API shows
        return StateOut.model_validate({k: v for k, v in state.items() if k in StateOut.model_fields})

    @app.get("/", include_in_schema=False)
    def root() -> RedirectResponse:
        return RedirectResponse("/dashboard/", status_code=303)

    app.include_router(routes.router)
    app.include_router(admin.router)
    app.include_router(doctor_routes.router)
    app.include_router(pages.router)  # the therapist's pages (web/pages/)
    dropped, refused_ws = proxy.dropped_messages(), RefusalLog("web")
    # Every refusal count by where it happened (the admin's GET /admin/security reads them).
    app.state.refusal_logs = {log.what: log for log in (refused_ws, dropped, limits.refused)}
    if upstream is not None and upstream.refused is not None:
        app.state.refusal_logs[upstream.refused.what] = upstream.refused
    app.state.viewers = proxy.Viewers()
    if upstream is not None:
        proxy.mount_dashboard(app, upstream=upstream, dropped=dropped, viewers=app.state.viewers,
                              login_alive=lambda token: sessions.get(token) is not None)
    app.add_middleware(AuthGate, sessions=sessions, refusals=refused_ws)
    return app
