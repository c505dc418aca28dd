"""``gazetable config check FILE`` and ``gazetable config default``."""

from __future__ import annotations

import logging
from pathlib import Path

import typer

from gazetable.service.config import Config, check_config

logger = logging.getLogger(__name__)
app = typer.Typer(help="The service configuration (one TOML file).", no_args_is_help=True)


@app.command("check")
def check(file: Path = typer.Argument(..., help="The config TOML to check.")) -> None:
    """Print every problem with its field path and line; exit 1 when there is any."""
    errors = check_config(file)
    if errors:
        for e in errors:
            typer.echo(f"{file}: {e}", err=True)
        typer.echo(f"{file}: {len(errors)} error(s)", err=True)
        raise typer.Exit(1)
    typer.echo(f"{file}: OK")


@app.command("default")
def default() -> None:
    """Print the embedded default config (the twin on the default rig) as JSON."""
    typer.echo(Config().model_dump_json(indent=2))
