"""Web-side commands and the web server's start-up for the composition root.

``gazetable user add NAME``, ``gazetable child erase CODE``, ``gazetable report SESSION --out F``;
``make_dashboard`` and ``start_web`` run the viser dashboard and uvicorn (in a thread) next to
the daemon's pipeline. Bound to 127.0.0.1 unless the config says otherwise.
"""

from __future__ import annotations

import dataclasses
import logging
import sys
import threading
import time
from pathlib import Path
from typing import TYPE_CHECKING, Any, Callable, Optional

import typer

from gazetable.core.rig import Rig
from gazetable.service.config import ConfigError, load_config
from gazetable.service.store import StoreError, open_store
from gazetable.web.models import Controls
from gazetable.web.storeview import StoreView, StoreViewError
from gazetable.web.users import UserDB, UserError, ensure_first_account

if TYPE_CHECKING:  # viser, matplotlib and uvicorn load only for the commands that use them
    from gazetable.web.dashboard import Dashboard

logger = logging.getLogger(__name__)

USERS_DB = "users.db"
RECORDINGS_DIR = "recordings"

user_app = typer.Typer(help="Therapist accounts.", no_args_is_help=True)
child_app = typer.Typer(help="Children (pseudonymous codes).", no_args_is_help=True)
ConfigOpt = typer.Option(None, "--config", "-c", help="Service config (TOML); default: the embedded one.")


def _data_dir(config: Optional[Path]) -> Path:
    try:
        return Path(load_config(config).data_dir)
    except ConfigError as exc:
        typer.echo(str(exc), err=True)
        raise typer.Exit(2) from None


@user_app.command("add")
def user_add(name: str = typer.Argument(..., help="Account name (2-64 letters, digits, '_', '.', '-')."),
             config: Optional[Path] = ConfigOpt,
             password_stdin: bool = typer.Option(False, "--password-stdin", help="Read the password from stdin.")) -> None:
    """Create a therapist account (the password is asked twice, or read from stdin)."""
    if password_stdin:
        password = sys.stdin.readline().rstrip("\n")
    else:
        password = typer.prompt("Password", hide_input=True, confirmation_prompt=True)
    db = UserDB(_data_dir(config) / USERS_DB)
    try:
        db.add(name, password)
    except UserError as exc:
        typer.echo(f"error: {exc}", err=True)
        raise typer.Exit(1) from None
    finally:
        db.close()
    typer.echo(f"account {name!r} created")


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
        erased = view.erase_child(code)
    finally:
        store.close()
    typer.echo(f"erased child {code!r}: " + ", ".join(f"{k} {v}" for k, v in erased.items() if v))


def report(session: int = typer.Argument(..., help="Session id."),
           out: Path = typer.Option(..., "--out", "-o", help="File to write: .pdf for the printable summary "
                                    "(two A4 pages), else the HTML report."),
           config: Optional[Path] = ConfigOpt) -> None:
    """Write a session's report: HTML (plots embedded) or, for a .pdf name, the printable summary."""
    from gazetable.web.pdf import render_pdf
    from gazetable.web.report import render_report

    data_dir = _data_dir(config)
    try:
        store = open_store(data_dir, readonly=True)
    except StoreError as exc:
        typer.echo(f"error: {exc}", err=True)
        raise typer.Exit(1) from None
    try:
        data = StoreView(store).report_data(session)
    except StoreViewError as exc:
        typer.echo(f"error: {exc} ({store.path})", err=True)
        raise typer.Exit(1) from None
    finally:
        store.close()
    try:
        if out.suffix.lower() == ".pdf":
            out.write_bytes(render_pdf(data))
        else:
            out.write_text(render_report(data), encoding="utf-8")
    except OSError as exc:
        typer.echo(f"error: cannot write {out}: {exc.strerror or exc}", err=True)
        raise typer.Exit(1) from None
    typer.echo(f"report of session {session} written to {out}")


def register(app: typer.Typer) -> None:
    app.add_typer(user_app, name="user")
    app.add_typer(child_app, name="child")
    app.command("report")(report)


# -- running the web side next to the daemon -----------------------------------------------------
def make_dashboard(app_config: Any, store: Any, rig: Rig, *, controls: Controls | None = None) -> "Dashboard":
    """The viser dashboard on loopback (port: web.port + 10 unless ``web.dashboard_port`` is set)."""
    from gazetable.web.dashboard import Dashboard

    web = app_config.web
    port = int(getattr(web, "dashboard_port", 0) or web.port + 10)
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
        viser_port: int | None = state.port
        controls = _with_dashboard(controls or state.controls, state)
    else:
        dashboard, provider, viser_port = None, state, None
    app = create_app(store=store, state_provider=provider, viser_port=viser_port, users=users, rig=rig,
                     controls=controls, recordings_dir=str(data_dir / RECORDINGS_DIR))
    host = app_config.web.host
    server = uvicorn.Server(uvicorn.Config(app, host=host, port=app_config.web.port if port is None else port,
                                           log_level="warning", lifespan="off", ws="websockets-sansio"))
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
    url = f"http://{host}:{bound}/"
    password = ensure_first_account(users)
    if password is not None:
        announce(f"gazetable: first run: log in at {url} as 'therapist' with one-time password {password}")
    else:
        announce(f"gazetable: dashboard and API at {url}")

    def stop() -> None:
        server.should_exit = True
        thread.join(timeout=5.0)
        if dashboard is not None:
            dashboard.stop()
        users.close()

    return url, stop
