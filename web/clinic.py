"""The clinic's pages: children and their sessions across every table (from the clinic store),
and the supervisor's live list of tables (through the router). Behind the login like the rest.

``app.state.clinic`` is a :class:`~gazetable.service.clinic.client.Clinic` (routes answer 503
naming the store when it is unreachable); ``app.state.tables`` a live-tables provider
(:class:`~gazetable.service.bus.supervise.TablesWatch`) on the supervisor screen, with
``app.state.dashboards`` mapping table ids to their dashboard URLs. Viewing a child's sessions
goes into the clinic's audit log.
"""

from __future__ import annotations

import html
import logging
from typing import Any

from fastapi import APIRouter, HTTPException, Path, Request
from fastapi.responses import HTMLResponse

from gazetable.service.clinic.pg import ClinicStoreError

logger = logging.getLogger(__name__)

router = APIRouter(tags=["clinic"])
Code = Path(pattern=r"^[A-Za-z0-9_\-]{1,32}$", description="Pseudonymous child code.")
TableId = Path(pattern=r"^[A-Za-z0-9_\-]{1,64}$", description="Table id.")
_GROUPS = ("robot", "therapist", "elsewhere")
_PAGE = """<!doctype html><html><head><meta charset="utf-8"><title>{title}</title><style>
body{{font-family:sans-serif;margin:1.5em;max-width:70em}}table{{border-collapse:collapse;margin:.5em 0}}
td,th{{border:1px solid #ccc;padding:.25em .6em;text-align:left}}.ok{{color:#060}}.bad{{color:#b00}}
nav a{{margin-right:1em}}</style></head><body><nav><a href="/clinic/children">Children</a>
<a href="/supervisor">Tables</a><a href="/dashboard/">This table</a></nav><h1>{title}</h1>{body}</body></html>"""


def _clinic(request: Request) -> Any:
    clinic = getattr(request.app.state, "clinic", None)
    if clinic is None:
        raise HTTPException(status_code=404, detail="no clinic store configured ([clinic] dsn)")
    return clinic


def _ask(fn: Any, *args: Any) -> Any:
    try:
        return fn(*args)
    except ClinicStoreError as exc:
        raise HTTPException(status_code=503, detail=str(exc)) from None


def _e(v: Any) -> str:
    return html.escape("" if v is None else str(v))


def _page(title: str, body: str) -> HTMLResponse:
    return HTMLResponse(_PAGE.format(title=_e(title), body=body))


def _table(headers: list[str], rows: list[list[str]], *, table_id: str) -> str:
    head = "".join(f"<th>{_e(h)}</th>" for h in headers)
    return (f'<table id="{table_id}"><tr>{head}</tr>' + "".join("<tr>" + "".join(f"<td>{c}</td>" for c in r) + "</tr>"
                                                          for r in rows) + "</table>")


def grouped_shares(attention: dict[str, float]) -> dict[str, float]:
    """Shares of attention on the robot, the therapist, any object and elsewhere."""
    out = {g: float(attention.get(g, 0.0)) for g in _GROUPS}
    out["objects"] = round(sum(v for k, v in attention.items() if k not in _GROUPS), 4)
    return out


# -- children -------------------------------------------------------------------------------------
@router.get("/clinic/api/children")
def children_json(request: Request) -> list[dict[str, Any]]:
    """Every child of the clinic with their sessions counted over all tables."""
    return [{**c, "registered": c["registered"].isoformat()} for c in _ask(_clinic(request).children)]


@router.get("/clinic/children", response_class=HTMLResponse, include_in_schema=False)
def children_page(request: Request) -> HTMLResponse:
    rows = [[f'<a href="/clinic/children/{_e(c["code"])}">{_e(c["code"])}</a>', _e(c["sessions"]),
             _e(", ".join(c["tables"])), _e(c["last_session"]), _e(c["first_table"])]
            for c in _ask(_clinic(request).children)]
    return _page("Children of the clinic", _table(["child", "sessions", "tables", "last session", "first seen at"],
                                                  rows, table_id="children"))


@router.get("/clinic/api/children/{code}")
def child_json(request: Request, code: str = Code) -> list[dict[str, Any]]:
    """A child's sessions at every table, oldest first, with attention shares and episodes."""
    clinic = _clinic(request)
    sessions = _ask(clinic.child_sessions, code)
    if not sessions and _ask(clinic.first_table_of, code) is None:
        raise HTTPException(status_code=404, detail=f"no child {code!r} in the clinic store")
    _ask(lambda: clinic.audit(who=_who(request), action="viewed_session", child_code=code,
                              detail="clinic child page"))
    return [{**s, "shares": grouped_shares(s["attention"])} for s in sessions]


def _who(request: Request) -> str:
    return str(request.scope["state"]["user"])


def _trend_svg(values: list[float], *, label: str) -> str:
    """One small line plot of a share (0..1) per session, oldest first."""
    if not values:
        return ""
    w, h = 320, 90
    step = w / max(1, len(values) - 1)
    pts = " ".join(f"{i * step:.1f},{h - v * h:.1f}" for i, v in enumerate(values))
    dots = "".join(f'<circle class="point" cx="{i * step:.1f}" cy="{h - v * h:.1f}" r="3"/>'
                   for i, v in enumerate(values))
    return (f'<figure><svg class="trend" width="{w + 10}" height="{h + 10}" viewBox="-5 -5 {w + 10} {h + 10}">'
            f'<polyline fill="none" stroke="#0072B2" stroke-width="2" points="{pts}"/>{dots}</svg>'
            f"<figcaption>{_e(label)}, per session</figcaption></figure>")


@router.get("/clinic/children/{code}", response_class=HTMLResponse, include_in_schema=False)
def child_page(request: Request, code: str = Code) -> HTMLResponse:
    sessions = child_json(request, code)
    rows = []
    for s in sessions:
        sh, ep = s["shares"], s["episodes"]
        link = f'/clinic/sessions/{_e(s["table_id"])}/{s["session_id"]}'
        rows.append([f'<a href="{link}">{_e(s["table_id"])} #{s["session_id"]}</a>', _e(s["started"]), _e(s["state"]),
                     *(f"{sh[g]:.0%}" for g in ("robot", "therapist", "objects", "elsewhere")),
                     _e(ep.get("eye_contact", {}).get("count", 0)), _e(ep.get("joint_attention", {}).get("count", 0))])
    body = _table(["session", "started", "state", "robot", "therapist", "objects", "elsewhere", "eye contacts",
                   "joint attention"], rows, table_id="sessions")
    body += _trend_svg([s["shares"]["robot"] for s in sessions], label="share of time on the robot")
    return _page(f"Child {code}", body)


@router.get("/clinic/api/sessions/{table_id}/{session_id}")
def session_json(request: Request, table_id: str = TableId,
                 session_id: int = Path(ge=1, le=2**63 - 1)) -> dict[str, Any]:
    clinic = _clinic(request)
    row = _ask(clinic.session_detail, table_id, session_id)
    if row is None:
        raise HTTPException(status_code=404, detail=f"no session {session_id} of table {table_id!r} in the clinic store")
    _ask(lambda: clinic.audit(who=_who(request), action="viewed_session", child_code=row["child_code"],
                              session_id=session_id, detail=f"clinic session page, table {table_id}"))
    return row


@router.get("/clinic/sessions/{table_id}/{session_id}", response_class=HTMLResponse, include_in_schema=False)
def session_page(request: Request, table_id: str = TableId, session_id: int = Path(ge=1, le=2**63 - 1)) -> HTMLResponse:
    row = session_json(request, table_id, session_id)
    counts = _table(["rows", "count"], [[_e(k), _e(v)] for k, v in row["counts"].items()], table_id="counts")
    episodes = _table(["kind", "target", "duration (s)", "caption"],
                      [[_e(e["kind"]), _e(e["target"]), f'{e["duration_s"]:.1f}', _e(e["caption"])]
                       for e in row["episodes"]], table_id="episodes")
    head = (f'<p>Child <a href="/clinic/children/{_e(row["child_code"])}">{_e(row["child_code"])}</a>, '
            f'started {_e(row["started"])}, {_e(row["state"])} {_e(row["stop_reason"])}</p>')
    return _page(f"Session {session_id} of table {table_id}", head + counts + episodes)


# -- the supervisor ----------------------------------------------------------------------------------
def _tables(request: Request) -> list[dict[str, Any]]:
    watch = getattr(request.app.state, "tables", None)
    if watch is None:
        raise HTTPException(status_code=404, detail="the live table list runs on the supervisor screen "
                            "(gazetable supervisor, with a supervisor certificate)")
    dashboards = getattr(request.app.state, "dashboards", {}) or {}
    out = []
    for t in watch.tables():
        st = t["state"] or {}
        health = {k: str(v.get("state", "?")) for k, v in (st.get("health") or {}).items()}
        out.append({"table_id": t["table_id"], "answering": t["state"] is not None, "session": st.get("session"),
                    "health": health, "ok": bool(health) and all(v == "ok" for v in health.values()),
                    "dashboard": dashboards.get(t["table_id"])})
    return out


@router.get("/supervisor/tables")
def tables_json(request: Request) -> list[dict[str, Any]]:
    """The tables on the bus now: session, sensors' health, dashboard link."""
    return _tables(request)


@router.get("/supervisor", response_class=HTMLResponse, include_in_schema=False)
def supervisor_page(request: Request) -> HTMLResponse:
    rows = []
    for t in _tables(request):
        s = t["session"] or {}
        session = (f'{_e(s.get("session_id"))} (child {_e(s.get("child_code") or "-")})' if s.get("running")
                   else "none")
        health = ", ".join(f"{_e(k)} {_e(v)}" for k, v in sorted(t["health"].items())) or "no answer"
        link = f'<a href="{_e(t["dashboard"])}">dashboard</a>' if t["dashboard"] else ""
        state = '<span class="ok">running</span>' if t["ok"] else '<span class="bad">degraded</span>'
        rows.append([_e(t["table_id"]), state if t["answering"] else '<span class="bad">not answering</span>',
                     session, health, link])
    return _page("Tables of the clinic", _table(["table", "state", "current session", "health", ""], rows,
                                                table_id="tables"))
