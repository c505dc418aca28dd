"""``gazetable certs init | issue | list | renew | router-config``: the clinic's CA and its
certificates for Zenoh over mutual TLS (keys 0600 under the config directory's ``certs/``)."""

from __future__ import annotations

import json
import logging
from pathlib import Path
from typing import Optional

import typer

from gazetable.service.clinic.acl import router_config
from gazetable.service.clinic.certs import (DEFAULT_DAYS, EXPIRY_WARNING_DAYS, ROLES, CertError, ClinicCA,
                                            default_certs_dir)

logger = logging.getLogger(__name__)
app = typer.Typer(help="The clinic's certificate authority: one certificate per table, robot, supervisor screen "
                  "and router (Zenoh over mutual TLS).", no_args_is_help=True)
DirOpt = typer.Option(None, "--dir", help="The certificate folder (default: $GAZETABLE_CONFIG_DIR/certs, "
                      "/etc/gazetable/certs as root, else ~/.config/gazetable/certs).")


def _ca(folder: Optional[Path]) -> ClinicCA:
    return ClinicCA(folder or default_certs_dir())


def _fail(exc: Exception) -> None:
    typer.echo(f"gazetable certs: {exc}", err=True)
    raise typer.Exit(1)


@app.command("init")
def init(folder: Optional[Path] = DirOpt,
         clinic: str = typer.Option("gazetable clinic", "--clinic", help="The clinic's name in the CA certificate.")
         ) -> None:
    """Create the clinic CA (once; keep ca.key on this machine only)."""
    try:
        path = _ca(folder).init(clinic=clinic)
    except (CertError, OSError) as exc:
        _fail(exc)
    typer.echo(f"clinic CA created: {path} (its key {path.with_name('ca.key')} is 0600; copy only ca.pem to "
               "tables, robots and the router)")


@app.command("issue")
def issue(name: str = typer.Argument(..., help="The certificate's common name (a table's is its table_id)."),
          role: str = typer.Option(..., "--role", help=f"One of {', '.join(ROLES)}."),
          table: Optional[str] = typer.Option(None, "--table", help="A robot's table id."),
          host: list[str] = typer.Option([], "--host", help="An address or DNS name it serves under (repeat; the "
                                         "router's, or a table listening for its robot on the network)."),
          days: int = typer.Option(DEFAULT_DAYS, "--days", help="Validity in days."),
          folder: Optional[Path] = DirOpt) -> None:
    """Issue a certificate and key signed by the clinic CA."""
    try:
        info = _ca(folder).issue(name, role=role, table=table, hosts=tuple(host), days=days)
    except (CertError, OSError) as exc:
        _fail(exc)
    ca = _ca(folder)
    typer.echo(f"{info.role} certificate {info.name}: {ca.cert_path(name)} and key {ca.key_path(name)} (0600), "
               f"valid until {info.not_after[:10]}; regenerate the router's config (gazetable certs router-config)")


@app.command("list")
def list_certs(folder: Optional[Path] = DirOpt,
               as_json: bool = typer.Option(False, "--json", help="One JSON document.")) -> None:
    """Every issued certificate with its role, table and expiry (days left)."""
    try:
        certs = _ca(folder).list()
    except CertError as exc:
        _fail(exc)
    if as_json:
        typer.echo(json.dumps([{"name": c.name, "role": c.role, "table": c.table, "hosts": list(c.hosts),
                                "not_after": c.not_after, "days_left": round(c.days_left(), 1)} for c in certs]))
        return
    for c in certs:
        left = c.days_left()
        flag = "EXPIRED" if left <= 0 else "RENEW SOON" if left < EXPIRY_WARNING_DAYS else "ok"
        typer.echo(f"{c.name}\t{c.role}\t{c.table or '-'}\t{c.not_after[:10]}\t{left:.0f} days\t{flag}")
    if not certs:
        typer.echo("no certificates issued yet", err=True)


@app.command("renew")
def renew(name: Optional[str] = typer.Argument(None, help="The certificate to renew."),
          expiring_within: Optional[int] = typer.Option(None, "--expiring-within",
                                                        help="Renew every certificate with fewer days left."),
          days: int = typer.Option(DEFAULT_DAYS, "--days", help="Validity of the new certificates in days."),
          folder: Optional[Path] = DirOpt) -> None:
    """A new key and certificate, same name, role and table (copy them to the machine that uses it)."""
    ca = _ca(folder)
    try:
        if expiring_within is not None:
            names = [c.name for c in ca.list() if c.days_left() < expiring_within]
        elif name is not None:
            names = [name]
        else:
            raise CertError("name a certificate or pass --expiring-within DAYS")
        for n in names:
            info = ca.renew(n, days=days)
            typer.echo(f"renewed {n}: valid until {info.not_after[:10]}")
    except (CertError, OSError) as exc:
        _fail(exc)
    if not names:
        typer.echo(f"no certificate expires within {expiring_within} days")


@app.command("router-config")
def router_config_cmd(router: str = typer.Option(..., "--router", help="The router's certificate name."),
                      listen: list[str] = typer.Option(["tls/0.0.0.0:7447"], "--listen",
                                                       help="TLS endpoint(s) to listen on (repeat)."),
                      out: Optional[Path] = typer.Option(None, "--out", help="Write here (default: print)."),
                      folder: Optional[Path] = DirOpt) -> None:
    """The router's Zenoh config (zenohd -c FILE, or gazetable router): TLS only, mutual
    authentication, access control per certificate from the registry."""
    try:
        text = json.dumps(router_config(_ca(folder), router_name=router, listen=list(listen)), indent=2)
    except CertError as exc:
        _fail(exc)
    if out is None:
        typer.echo(text)
        return
    out.write_text(text + "\n", encoding="utf-8")
    typer.echo(f"router config written to {out}")
