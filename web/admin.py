"""Admin-only routes: accounts, the export of everything; and the role check every admin route uses.

A therapist (or anyone whose account is gone) calling one gets 403 naming the role needed.
Every admin route carries the ``admin`` tag, so the OpenAPI document lists exactly them (the
tests and bench/security.py call each as a therapist).
"""

from __future__ import annotations

import json
import logging
from collections.abc import Iterator

from fastapi import APIRouter, Depends, HTTPException, Request
from fastapi.responses import StreamingResponse

from gazetable.web.models import OneTimePassword, RoleChange, UserCreate, UserOut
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


router = APIRouter(tags=[ADMIN_TAG], dependencies=[Depends(require_admin)],
                   responses={403: {"description": "admin role needed"}})


def _users(request: Request) -> UserDB:
    return request.app.state.users


def _user_error(exc: UserError) -> HTTPException:
    text = str(exc)
    return HTTPException(status_code=404 if text.startswith("no user") else
                         409 if "already exists" in text or "only admin" in text else 422, detail=text)


@router.get("/users", response_model=list[UserOut])
def list_users(request: Request) -> list[UserOut]:
    return [UserOut(name=u.name, role=u.role, one_time=u.one_time, created_s=u.created_s)  # type: ignore[arg-type]
            for u in _users(request).list()]


@router.post("/users", response_model=OneTimePassword, status_code=201)
def add_user(request: Request, body: UserCreate) -> OneTimePassword:
    """Create an account; without a password, a one-time one is made and returned once."""
    password = body.password or new_password()
    try:
        _users(request).add(body.name, password, role=body.role, one_time=body.password is None)
    except UserError as exc:
        raise _user_error(exc) from None
    logger.info("account %s (%s) created by %s", body.name, body.role, request.scope["state"]["user"])
    return OneTimePassword(name=body.name, one_time_password=None if body.password else password)


@router.put("/users/{name}/role", response_model=UserOut)
def set_role(request: Request, name: str, body: RoleChange) -> UserOut:
    try:
        _users(request).set_role(name, body.role)
    except UserError as exc:
        raise _user_error(exc) from None
    logger.info("account %s made %s by %s", name, body.role, request.scope["state"]["user"])
    return next(UserOut(name=u.name, role=u.role, one_time=u.one_time, created_s=u.created_s)  # type: ignore[arg-type]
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
    logger.info("password of %s reset by %s; %d login(s) ended", name, request.scope["state"]["user"], ended)
    return OneTimePassword(name=name, one_time_password=password, logins_ended=ended)


@router.delete("/users/{name}", response_model=OneTimePassword)
def remove_user(request: Request, name: str) -> OneTimePassword:
    """Delete an account (not the last admin); its logins end."""
    try:
        _users(request).remove(name)
    except UserError as exc:
        raise _user_error(exc) from None
    ended = request.app.state.sessions.drop_user(name)
    logger.info("account %s removed by %s; %d login(s) ended", name, request.scope["state"]["user"], ended)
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
    return StreamingResponse(export_all_chunks(view), media_type="application/json",
                             headers={"content-disposition": 'attachment; filename="gazetable_export.json"'})
