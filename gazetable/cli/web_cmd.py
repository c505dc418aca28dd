"""Web-side commands and the web server's start-up for the composition root.

``gazetable user add|list|role|remove|reset``, ``gazetable child erase CODE``,
``gazetable report SESSION --out F``, ``gazetable audit [--child CODE] [--since DATE]``;
``make_dashboard`` and ``start_web`` run the viser dashboard and uvicorn (in a thread) next to
the daemon's pipeline. Bound to 127.0.0.1 unless the config says otherwise.
"""

from __future__ import annotations

import contextlib
import dataclasses
import logging
import sys
import threading
import time
from pathlib import Path
from typing import TYPE_CHECKING, Any, Callable, Iterator, Optional

import typer

from gazetable.core.rig import Rig
from gazetable.service.config import ConfigError, load_config, tls_problem
from gazetable.service.store import StoreError, open_store
from gazetable.service.store.audit import local_who, parse_since
from gazetable.web.models import Controls
from gazetable.web.storeview import StoreView, StoreViewError
from gazetable.web.users import UserDB, UserError, ensure_first_account, new_password

if TYPE_CHECKING:  # viser, matplotlib and uvicorn load only for the commands that use them
    from gazetable.web.dashboard import Dashboard
    from gazetable.web.upstream import Upstream

logger = logging.getLogger(__name__)

USERS_DB = "users.db"
RECORDINGS_DIR = "recordings"

user_app = typer.Typer(help="Accounts and their roles (therapist, admin).", no_args_is_help=True)
child_app = typer.Typer(help="Children (pseudonymous codes).", no_args_is_help=True)
ConfigOpt = typer.Option(None, "--config", "-c", help="Service config (TOML); default: the embedded one.")


def _data_dir(config: Optional[Path]) -> Path:
    try:
        return Path(load_config(config).data_dir)
    except ConfigError as exc:
        typer.echo(str(exc), err=True)
        raise typer.Exit(2) from None


@contextlib.contextmanager
def _one_line(*errors: type[Exception]) -> Iterator[None]:
    """``errors`` raised inside become one ``error: ...`` line on stderr and exit code 1."""
    try:
        yield
    except errors as exc:
        typer.echo(f"error: {exc}", err=True)
        raise typer.Exit(1) from None


@contextlib.contextmanager
def _user_db(config: Optional[Path]) -> Iterator[UserDB]:
    """The accounts database, closed on the way out; a UserError is one line, exit 1."""
    data_dir = _data_dir(config)
    with _one_line(UserError):
        db = UserDB(data_dir / USERS_DB)
        try:
            yield db
        finally:
            db.close()


@user_app.command("add")
def user_add(name: str = typer.Argument(..., help="Account name (2-64 letters, digits, '_', '.', '-')."),
             config: Optional[Path] = ConfigOpt,
             role: str = typer.Option("therapist", "--role", help="therapist or admin."),
             password_stdin: bool = typer.Option(False, "--password-stdin", help="Read the password from stdin.")) -> None:
    """Create an account (the password is asked twice, or read from stdin)."""
    if password_stdin:
        password = sys.stdin.readline().rstrip("\n")
    else:
        password = typer.prompt("Password", hide_input=True, confirmation_prompt=True)
    with _user_db(config) as db:
        db.add(name, password, role=role)
    typer.echo(f"account {name!r} ({role}) created")


@user_app.command("list")
def user_list(config: Optional[Path] = ConfigOpt) -> None:
    """Every account with its role (and whether it still has a one-time password)."""
    with _user_db(config) as db:
        for u in db.list():
            typer.echo(f"{u.name}\t{u.role}" + ("\tone-time password" if u.one_time else ""))


@user_app.command("role")
def user_role(name: str = typer.Argument(..., help="Account name."),
              role: str = typer.Argument(..., help="therapist or admin."),
              config: Optional[Path] = ConfigOpt) -> None:
    """Make an account a therapist or an admin (the last admin stays one)."""
    with _user_db(config) as db:
        db.set_role(name, role)
    typer.echo(f"account {name!r} is now {role}")


@user_app.command("remove")
def user_remove(name: str = typer.Argument(..., help="Account name."), config: Optional[Path] = ConfigOpt) -> None:
    """Delete an account (not the last admin); a running service ends its logins at their next request."""
    with _user_db(config) as db:
        db.remove(name)
    typer.echo(f"account {name!r} removed")


@user_app.command("reset")
def user_reset(name: str = typer.Argument(..., help="Account name."), config: Optional[Path] = ConfigOpt) -> None:
    """Give an account a new one-time password (printed once); its logins end."""
    password = new_password()
    with _user_db(config) as db:
        db.set_password(name, password, one_time=True)
    typer.echo(f"account {name!r}: one-time password {password} (change it after logging in)")


@child_app.command("erase")
def child_erase(code: str = typer.Argument(..., help="The child's pseudonymous code."),
                config: Optional[Path] = ConfigOpt,
                yes: bool = typer.Option(False, "--yes", help="Do not ask (scripts); the code is still checked.")) -> None:
    """Remove every row and recording of one child, after confirmation. Other children stay."""
    data_dir = _data_dir(config)
    try:
        store = open_store(data_dir)
    except StoreError as exc:
        typer.echo(f"error: {exc} (while the service runs, erase through the API instead)", err=True)
        raise typer.Exit(1) from None
    try:
        view = StoreView(store, recordings_dir=data_dir / RECORDINGS_DIR)
        sessions = [s for s in store.list_sessions(child_code=code)]
        if not any(c["code"] == code for c in store.list_children()):
            typer.echo(f"error: no child {code!r} in {store.path}", err=True)
            raise typer.Exit(1)
        if not yes:
            typer.echo(f"This erases child {code!r}: {len(sessions)} session(s) with all their data. It cannot be undone.")
            if typer.prompt("Type the code again to confirm") != code:
                typer.echo("not confirmed; nothing erased")
                raise typer.Exit(1)
        erased = view.erase_child(code, who=local_who())
    finally:
        store.close()
    typer.echo(f"erased child {code!r}: " + ", ".join(f"{k} {v}" for k, v in erased.items() if v))


def report(session: int = typer.Argument(..., help="Session id."),
           out: Path = typer.Option(..., "--out", "-o", help="File to write: .pdf for the printable summary "
                                    "(two A4 pages), else the HTML report."),
           config: Optional[Path] = ConfigOpt) -> None:
    """Write a session's report: HTML (plots embedded) or, for a .pdf name, the printable summary;
    the view goes into the audit log."""
    from gazetable.web.pdf import render_pdf
    from gazetable.web.report import render_report

    with _reading_store(config) as store:
        view = StoreView(store)
        try:
            data = view.report_data(session)
        except StoreViewError as exc:
            typer.echo(f"error: {exc} ({store.path})", err=True)
            raise typer.Exit(1) from None
        try:
            if out.suffix.lower() == ".pdf":
                out.write_bytes(render_pdf(data))
            else:
                out.write_text(render_report(data), encoding="utf-8")
        except OSError as exc:
            typer.echo(f"error: cannot write {out}: {exc.strerror or exc}", err=True)
            raise typer.Exit(1) from None
        view.audit(local_who(), "viewed_report", session_id=session, detail=f"gazetable report --out {out.name}")
    typer.echo(f"report of session {session} written to {out}")


@contextlib.contextmanager
def _reading_store(config: Optional[Path]) -> Iterator[Any]:
    """The store read-only (it works beside the running service); a StoreError is one line, exit 1."""
    data_dir = _data_dir(config)
    with _one_line(StoreError):
        store = open_store(data_dir, readonly=True)
        try:
            yield store
        finally:
            store.close()


def audit(child: Optional[str] = typer.Option(None, "--child", help="Only this child's code."),
          since: Optional[str] = typer.Option(None, "--since", help="From this date (YYYY-MM-DD, local) or ISO time."),
          config: Optional[Path] = ConfigOpt) -> None:
    """Who viewed, exported, erased or calibrated what, and when (oldest first, tab-separated)."""
    try:
        since_s = parse_since(since) if since else None
    except ValueError as exc:
        typer.echo(f"error: --{exc}", err=True)
        raise typer.Exit(2) from None
    with _reading_store(config) as store:
        rows = store.audit_log(child_code=child, since_s=since_s)
    for r in rows:
        typer.echo("\t".join("-" if r[k] is None else str(r[k])
                              for k in ("at", "who", "action", "child_code", "session_id", "detail")))
    if not rows:
        typer.echo("no audit rows" + (f" for child {child!r}" if child else "") + (f" since {since}" if since else ""),
                   err=True)


def register(app: typer.Typer) -> None:
    app.add_typer(user_app, name="user")
    app.add_typer(child_app, name="child")
    app.command("report")(report)
    app.command("audit")(audit)


# -- running the web side next to the daemon -----------------------------------------------------
def make_dashboard(app_config: Any, store: Any, rig: Rig, *, controls: Controls | None = None) -> "Dashboard":
    """The viser dashboard on loopback, on port web.port + 10 (viser moves on when it is taken)."""
    from gazetable.web.dashboard import Dashboard

    web = app_config.web
    port = int(web.port) + 10
    view = StoreView(store, recordings_dir=Path(app_config.data_dir) / RECORDINGS_DIR)
    return Dashboard(rig, view=view, controls=controls, host="127.0.0.1", port=port)


def _with_dashboard(controls: Controls, dash: "Dashboard") -> Controls:
    """Controls that also tell the dashboard when the API starts or stops a session or renames an object."""
    start, stop, relabel = controls.on_session_start, controls.on_session_stop, controls.on_object_label

    def on_start(sid: int, code: str, allow_video: bool) -> None:
        dash.set_session(sid, code, allow_video=allow_video)
        if start is not None:
            start(sid, code, allow_video)

    def on_stop(sid: int) -> None:
        if dash.live.session_id == sid:
            dash.set_session(None, None)
        if stop is not None:
            stop(sid)

    def on_label(object_id: str, label: str) -> None:
        dash.live.relabel(object_id, label)  # the next rename checks against it at once
        if relabel is not None:
            relabel(object_id, label)

    return dataclasses.replace(controls, on_session_start=on_start, on_session_stop=on_stop, on_object_label=on_label)


def serving_options(web: Any) -> tuple[dict[str, Any], bool, str]:
    """uvicorn's TLS and forwarded-header options for ``[web]``, whether cookies are Secure, and the scheme.

    X-Forwarded-For/-Proto count only with ``behind_proxy`` and only from ``trusted_proxies``
    (uvicorn trusts 127.0.0.1 by default, which would let any local process pick its address).
    """
    cert, key = getattr(web, "tls_cert", None), getattr(web, "tls_key", None)
    behind = bool(getattr(web, "behind_proxy", False))
    options: dict[str, Any] = {"proxy_headers": behind}
    if behind:
        options["forwarded_allow_ips"] = ",".join(web.trusted_proxies)
    if cert is not None:
        problem = tls_problem(web)
        if problem is not None:
            raise RuntimeError(problem)
        options.update(ssl_certfile=str(cert), ssl_keyfile=str(key))
    return options, cert is not None or behind, "https" if cert is not None else "http"


def start_web(app_config: Any, store: Any, state: "Dashboard | Callable[[], dict[str, Any]]", rig: Rig, *,
              controls: Controls | None = None, port: int | None = None,
              announce: Callable[[str], None] = print) -> tuple[str, Callable[[], None]]:
    """Serve the API (and the dashboard proxy, when ``state`` is a Dashboard) with uvicorn in a thread.

    On the first run (no accounts yet) a ``therapist`` account is created and its one-time
    password announced together with the URL. Returns the URL and a function that stops the
    server (and the dashboard) and joins the thread.
    """
    import uvicorn

    from gazetable.web.app import create_app
    from gazetable.web.dashboard import Dashboard

    data_dir = Path(app_config.data_dir)
    users = UserDB(data_dir / USERS_DB)
    if isinstance(state, Dashboard):
        dashboard: "Dashboard | None" = state
        provider = state.live.snapshot
        upstream: "Upstream | None" = state.upstream
        controls = _with_dashboard(controls or state.controls, state)
    else:
        dashboard, provider, upstream = None, state, None
    options, secure, scheme = serving_options(app_config.web)
    app = create_app(store=store, state_provider=provider, upstream=upstream, users=users, rig=rig,
                     controls=controls, recordings_dir=str(data_dir / RECORDINGS_DIR), cookie_secure=secure)
    if dashboard is not None:
        dashboard.viewers = app.state.viewers.names  # the replay's audit rows name who has it open
    host = app_config.web.host
    server = uvicorn.Server(uvicorn.Config(app, host=host, port=app_config.web.port if port is None else port,
                                           log_level="warning", lifespan="off", ws="websockets-sansio", **options))
    thread = threading.Thread(target=server.run, name="web", daemon=True)
    thread.start()
    deadline = time.monotonic() + 10.0
    while not server.started and thread.is_alive() and time.monotonic() < deadline:
        time.sleep(0.02)
    if not server.started:
        server.should_exit = True
        thread.join(timeout=2.0)
        users.close()
        raise RuntimeError(f"web server could not listen on {host}:{app_config.web.port} "
                           "(port in use? set web.port in the config)")
    bound = server.servers[0].sockets[0].getsockname()[1]
    url = f"{scheme}://{host}:{bound}/"
    password = ensure_first_account(users)
    if password is not None:
        announce(f"gazetable: first run: log in at {url} as 'therapist' (admin) with one-time password {password}")
    else:
        announce(f"gazetable: dashboard and API at {url}")

    def stop() -> None:
        server.should_exit = True
        thread.join(timeout=5.0)
        if dashboard is not None:
            dashboard.stop()
        users.close()

    return url, stop
