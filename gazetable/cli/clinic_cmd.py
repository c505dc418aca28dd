"""``gazetable clinic init | status | erase | retention`` (the clinic store), ``gazetable router``
(the clinic's Zenoh router, mTLS) and ``gazetable supervisor`` (the supervisor screen)."""

from __future__ import annotations

import contextlib
import json
import logging
import signal
import socket
import threading
from collections.abc import Iterator
from pathlib import Path
from typing import Any, Optional

import psycopg
import typer

from gazetable.service.clinic import pg, pgschema, queries
from gazetable.service.clinic.settings import ClinicConfig
from gazetable.service.config import ConfigError, load_config

logger = logging.getLogger(__name__)
app = typer.Typer(help="The clinic store (PostgreSQL) every table replicates to.", no_args_is_help=True)
ConfigOpt = typer.Option(None, "--config", "-c", help="A config with a clinic section (a table's or the "
                         "supervisor's).")


def _clinic_config(config: Optional[Path]) -> ClinicConfig:
    try:
        cfg = load_config(config).clinic
    except ConfigError as exc:
        typer.echo(str(exc), err=True)
        raise typer.Exit(2) from None
    if cfg is None:
        typer.echo(f"gazetable clinic: {config or 'the default config'} has no [clinic] section (dsn = ...)", err=True)
        raise typer.Exit(2)
    return cfg


@contextlib.contextmanager
def _connection(config: Optional[Path]) -> Iterator[Any]:
    cfg = _clinic_config(config)
    try:
        with pg.connect(cfg, autocommit=True) as conn:
            yield conn
    except (pg.ClinicStoreError, psycopg.Error) as exc:
        typer.echo(f"gazetable clinic: {pg.where(cfg)}: {pg.first_line(exc)}", err=True)
        raise typer.Exit(1) from None


@app.command("init")
def init(config: Optional[Path] = ConfigOpt,
         retention_months: Optional[int] = typer.Option(None, "--retention-months", min=0,
                                                        help="Delete gaze samples of sessions older than this "
                                                             "(0: keep); summaries stay.")) -> None:
    """Create or upgrade the clinic store's schema (idempotent)."""
    with _connection(config) as conn:
        before, after = pgschema.init_clinic(conn)
        if retention_months is not None:
            queries.set_retention(conn, retention_months)
    typer.echo(f"clinic store schema: clinic {before[0]} -> {after[0]}, store {before[1]} -> {after[1]}")


@app.command("status")
def status(config: Optional[Path] = ConfigOpt,
           as_json: bool = typer.Option(False, "--json", help="One JSON document.")) -> None:
    """Each table's replication: host, last contact, rows waiting, lag."""
    with _connection(config) as conn:
        why = pgschema.mismatch(pgschema.versions(conn))
        rows = queries.status(conn) if why is None or "newer" in why or "older" in why else []
        months = queries.retention_months(conn) if why is None else None
    if as_json:
        typer.echo(json.dumps({"schema": why or "ok", "retention_months": months, "tables": rows}, default=str))
        return
    typer.echo(f"schema: {why or 'ok'}; retention: {f'{months} months' if months else 'keep everything'}")
    for r in rows:
        lag = f"lag {float(r['lag_s']):.1f} s" if r["backlog_rows"] else "caught up"
        typer.echo(f"{r['table_id']}\t{r['host']}\tlast contact {float(r['seen_age_s']):.0f} s ago\t"
                   f"{r['backlog_rows']} rows waiting\t{lag}\t{r['rows_received']} rows in all"
                   + (f"\tPAUSED: {r['paused']}" if r["paused"] else ""))
    if not rows:
        typer.echo("no table has replicated yet", err=True)


@app.command("erase")
def erase(code: str = typer.Argument(..., help="The child's pseudonymous code."), config: Optional[Path] = ConfigOpt,
          yes: bool = typer.Option(False, "--yes", help="Do not ask (scripts)."),
          who: str = typer.Option("", "--who", help="Who erases (default: local:<os user>).")) -> None:
    """Erase a child in the clinic store; every table erases them at its next connection."""
    from gazetable.service.store.audit import local_who

    if not yes and typer.prompt(f"This erases child {code!r} in the clinic store and on every table. Type the "
                                "code again to confirm") != code:
        typer.echo("not confirmed; nothing erased")
        raise typer.Exit(1)
    with _connection(config) as conn:
        with conn.transaction():
            removed = queries.erase_child(conn, code, who=who or local_who(), origin="clinic")
    typer.echo(f"erased child {code!r} in the clinic store: " + (", ".join(f"{k} {v}" for k, v in removed.items() if v)
                                                                  or "no rows") + "; tables follow at their next connection")


@app.command("retention")
def retention(months: Optional[int] = typer.Option(None, "--months", min=0, help="Set the period (0: keep all)."),
              config: Optional[Path] = ConfigOpt) -> None:
    """Apply the clinic's retention period now (and set it with --months); tables apply it to
    their own stores at their next hourly check."""
    with _connection(config) as conn:
        with conn.transaction():
            if months is not None:
                queries.set_retention(conn, months)
            removed = queries.apply_retention(conn)
            period = queries.retention_months(conn)
    typer.echo(f"retention: {f'{period} months' if period else 'keep everything'}; deleted "
               + (", ".join(f"{k} {v}" for k, v in removed.items()) or "nothing"))


def _wait_for_signal() -> None:
    stop = threading.Event()
    for sig in (signal.SIGTERM, signal.SIGINT):
        signal.signal(sig, lambda *_: stop.set())
    while not stop.wait(0.1):
        pass


def router(certs_dir: Optional[Path] = typer.Option(None, "--dir", help="The certificate folder (gazetable certs)."),
           name: str = typer.Option(..., "--router", help="The router's certificate name."),
           listen: list[str] = typer.Option(["tls/0.0.0.0:7447"], "--listen", help="TLS endpoint(s) (repeat).")) -> None:
    """Run the clinic's Zenoh router (the same core as zenohd): TLS only, mutual authentication,
    access control per certificate. Accepted links are logged with address and common name."""
    import zenoh

    from gazetable.service.clinic.acl import router_config
    from gazetable.service.clinic.certs import CertError, ClinicCA, default_certs_dir

    try:
        conf = router_config(ClinicCA(certs_dir or default_certs_dir()), router_name=name, listen=list(listen))
    except CertError as exc:
        typer.echo(f"gazetable router: {exc}", err=True)
        raise typer.Exit(2) from None
    zenoh.init_log_from_env_or("warn,zenoh_link_tls=debug")
    with zenoh.open(zenoh.Config.from_json5(json.dumps(conf))):
        typer.echo(f"gazetable router: listening on {', '.join(listen)} for {len(conf['access_control']['subjects'])} "
                   "certificate(s)", err=True)
        _wait_for_signal()


def supervisor(config: Optional[Path] = ConfigOpt) -> None:
    """The supervisor screen: every table live through the router and the clinic's children and
    sessions, behind the login (its certificate's name is the config's table_id)."""
    import zenoh

    from gazetable.cli.web_cmd import start_web
    from gazetable.core.rig import default_rig
    from gazetable.service.bus import bus_config_from, client_config
    from gazetable.service.bus.supervise import TablesWatch
    from gazetable.service.clinic.client import Clinic
    from gazetable.service.store import StoreError, open_store

    try:
        cfg = load_config(config)
    except ConfigError as exc:
        typer.echo(str(exc), err=True)
        raise typer.Exit(2) from None
    if cfg.clinic is None or not cfg.zenoh.connect:
        typer.echo("gazetable supervisor: the config needs [clinic] and [zenoh] connect (the router) with tls",
                   err=True)
        raise typer.Exit(2)
    bus = bus_config_from(cfg.table_id, cfg.zenoh)
    with contextlib.ExitStack() as stack:
        try:
            store = stack.enter_context(open_store(cfg.data_dir))
            session = stack.enter_context(zenoh.open(client_config(list(bus.connect), tls=bus.tls)))
        except (StoreError, zenoh.ZError) as exc:
            typer.echo(f"gazetable supervisor: cannot start: {exc}", err=True)
            raise typer.Exit(2) from None
        watch = TablesWatch(session)
        stack.callback(watch.close)
        clinic = Clinic(cfg.clinic, where=f"supervisor:{socket.gethostname()}")
        url, stop = start_web(cfg, store, lambda: {"health": {}}, default_rig(), clinic=clinic, tables=watch,
                              dashboards=cfg.clinic.dashboards,
                              announce=lambda line: typer.echo(line + " (supervisor page: /supervisor)", err=True))
        stack.callback(stop)
        _wait_for_signal()


def register(root: typer.Typer) -> None:
    root.add_typer(app, name="clinic")
    root.command("router")(router)
    root.command("supervisor")(supervisor)
