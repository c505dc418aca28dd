"""Admin-only routes: accounts, the export of everything, the audit log; the role check they use.

A therapist (or anyone whose account is gone) calling one gets 403 naming the role needed.
Every admin route carries the ``admin`` tag, so the OpenAPI document lists exactly them (the
tests and bench/security.py call each as a therapist).
"""

from __future__ import annotations

import html
import json
import logging
from collections.abc import Iterator
from typing import Any

from fastapi import APIRouter, Depends, HTTPException, Query, Request
from fastapi.responses import HTMLResponse, StreamingResponse

from gazetable.service.store.audit import parse_since
from gazetable.web.models import AuditRow, OneTimePassword, RoleChange, UserCreate, UserOut
from gazetable.web.storeview import StoreView
from gazetable.web.users import UserDB, UserError, new_password

logger = logging.getLogger(__name__)

ADMIN_TAG = "admin"


def require_admin(request: Request) -> str:
    """The calling account's name when it is an admin, else 403."""
    user = request.scope["state"]["user"]
    role = request.app.state.users.role(user)
    if role != "admin":
        raise HTTPException(status_code=403, detail=f"admin role needed ({user!r} is "
                            f"{'a ' + role if role else 'no longer an account'})")
    return user


def admin_router() -> APIRouter:
    """A router whose every route needs the admin role (tagged admin, its 403 documented)."""
    return APIRouter(tags=[ADMIN_TAG], dependencies=[Depends(require_admin)],
                     responses={403: {"description": "admin role needed"}})


router = admin_router()


def _users(request: Request) -> UserDB:
    return request.app.state.users


def _audit_account(request: Request, detail: str) -> None:
    who = request.scope["state"]["user"]
    request.app.state.view.store.add_audit(who=who, action="account_changed", detail=detail)
    logger.info("%s by %s", detail, who)


def _user_error(exc: UserError) -> HTTPException:
    text = str(exc)
    return HTTPException(status_code=404 if text.startswith("no user") else
                         409 if "already exists" in text or "only admin" in text else 422, detail=text)


@router.get("/users", response_model=list[UserOut])
def list_users(request: Request) -> list[UserOut]:
    return [UserOut(name=u.name, role=u.role, one_time=u.one_time, created_s=u.created_s)
            for u in _users(request).list()]


@router.post("/users", response_model=OneTimePassword, status_code=201)
def add_user(request: Request, body: UserCreate) -> OneTimePassword:
    """Create an account; without a password, a one-time one is made and returned once."""
    password = body.password or new_password()
    try:
        _users(request).add(body.name, password, role=body.role, one_time=body.password is None)
    except UserError as exc:
        raise _user_error(exc) from None
    _audit_account(request, f"account {body.name} ({body.role}) created")
    return OneTimePassword(name=body.name, one_time_password=None if body.password else password)


@router.put("/users/{name}/role", response_model=UserOut)
def set_role(request: Request, name: str, body: RoleChange) -> UserOut:
    try:
        _users(request).set_role(name, body.role)
    except UserError as exc:
        raise _user_error(exc) from None
    _audit_account(request, f"account {name} made {body.role}")
    return next(UserOut(name=u.name, role=u.role, one_time=u.one_time, created_s=u.created_s)
                for u in _users(request).list() if u.name == name)


@router.post("/users/{name}/password", response_model=OneTimePassword)
def reset_password(request: Request, name: str) -> OneTimePassword:
    """A new one-time password for a forgotten one; every login of that account ends."""
    password = new_password()
    try:
        _users(request).set_password(name, password, one_time=True)
    except UserError as exc:
        raise _user_error(exc) from None
    ended = request.app.state.sessions.drop_user(name)
    _audit_account(request, f"password of {name} reset; {ended} login(s) ended")
    return OneTimePassword(name=name, one_time_password=password, logins_ended=ended)


@router.delete("/users/{name}", response_model=OneTimePassword)
def remove_user(request: Request, name: str) -> OneTimePassword:
    """Delete an account (not the last admin); its logins end."""
    try:
        _users(request).remove(name)
    except UserError as exc:
        raise _user_error(exc) from None
    ended = request.app.state.sessions.drop_user(name)
    _audit_account(request, f"account {name} removed; {ended} login(s) ended")
    return OneTimePassword(name=name, one_time_password=None, logins_ended=ended)


def export_all_chunks(view: StoreView) -> Iterator[str]:
    """Every child and every session's data as one JSON document, a session at a time."""
    yield '{"children": ' + json.dumps(view.list_children()) + ', "sessions": ['
    for i, s in enumerate(view.list_sessions()):
        yield ("," if i else "") + view.report_data(int(s["session_id"])).to_json()
    yield "]}"


@router.get("/export")
def export_all(request: Request) -> StreamingResponse:
    """Every child and session (gaze, attention, episodes, markers, cues, labels) as JSON."""
    view: StoreView = request.app.state.view
    view.store.add_audit(who=request.scope["state"]["user"], action="exported_all",
                         detail=f"{len(view.list_children())} children, {len(view.list_sessions())} sessions")
    return StreamingResponse(export_all_chunks(view), media_type="application/json",
                             headers={"content-disposition": 'attachment; filename="gazetable_export.json"'})


@router.get("/admin/security", response_model=dict[str, dict[str, int]])
def security_counts(request: Request) -> dict[str, dict[str, int]]:
    """Refused connections, dropped dashboard messages and refused logins since start, by reason."""
    return {what: dict(log.counts) for what, log in request.app.state.refusal_logs.items()}


def _audit_rows(request: Request, child: str | None, since: str | None, limit: int) -> list[dict[str, Any]]:
    try:
        since_s = parse_since(since) if since else None
    except ValueError as exc:
        raise HTTPException(status_code=422, detail=str(exc)) from None
    return request.app.state.view.store.audit_log(child_code=child or None, since_s=since_s, limit=limit)


@router.get("/audit", response_model=list[AuditRow])
def audit_log(request: Request, child: str | None = Query(default=None, max_length=32, description="Child code."),
              since: str | None = Query(default=None, max_length=40, description="YYYY-MM-DD or ISO date-time."),
              limit: int = Query(default=1000, ge=1, le=100_000, description="The newest this many rows.")
              ) -> list[AuditRow]:
    """Who viewed, exported, erased or calibrated what, and when (oldest first)."""
    return [AuditRow.model_validate(r) for r in _audit_rows(request, child, since, limit)]


_AUDIT_PAGE = """<!doctype html><html><head><meta charset="utf-8"><title>gazetable audit log</title>
<style>body{{font-family:sans-serif;margin:2em}}table{{border-collapse:collapse}}td,th{{border:1px solid #ccc;
padding:.2em .5em;text-align:left}}.err{{color:#b00}}</style></head><body><h1>Audit log</h1>
<form method="get" action="/admin/audit"><label>Child <input name="child" value="{child}"></label>
<label>Since <input name="since" value="{since}" placeholder="YYYY-MM-DD"></label>
<button type="submit">Show</button></form><p class="err">{error}</p><p>{count} row(s), newest {limit} at most.</p>
<table id="audit"><tr><th>when</th><th>who</th><th>what</th><th>child</th><th>session</th><th>detail</th></tr>
{rows}</table></body></html>"""


@router.get("/admin/audit", response_class=HTMLResponse)
def audit_page(request: Request, child: str = Query(default="", max_length=32),
               since: str = Query(default="", max_length=40)) -> HTMLResponse:
    """The audit log as a page, filtered by child code and start date."""
    error, found = "", []
    try:
        found = _audit_rows(request, child, since, 1000)
    except HTTPException as exc:
        error = str(exc.detail)
    cells = ("at", "who", "action", "child_code", "session_id", "detail")
    rows = "\n".join("<tr>" + "".join(f"<td>{html.escape('' if r[c] is None else str(r[c]))}</td>" for c in cells)
                     + "</tr>" for r in found)
    return HTMLResponse(_AUDIT_PAGE.format(child=html.escape(child), since=html.escape(since),
                                           error=html.escape(error), count=len(found), limit=1000, rows=rows))
