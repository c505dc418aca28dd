"""``gazetable twin``: pre-render a scenario of the synthetic table, list the scenarios."""

from __future__ import annotations

import logging
from pathlib import Path

import typer
from gazetable.core.progress import Progress
from gazetable.core.rig import RigError, default_rig, load_rig
from gazetable.drivers.twin.head import DEPTH_GAIN, IDENTITIES
from gazetable.drivers.twin.scenario import ScenarioError, load_scenario, scenario_names
from gazetable.drivers.twin.session import cached_session, render_session

logger = logging.getLogger(__name__)
app = typer.Typer(help="The synthetic table (twin): rendered sensors with exact ground truth.",
                  no_args_is_help=True)


def _rig(path: Path | None):
    try:
        return load_rig(path) if path else default_rig()
    except RigError as exc:
        typer.echo(f"error: {exc}", err=True)
        raise typer.Exit(2)


@app.command("render")
def render_cmd(
    scenario: str = typer.Argument(..., help="A shipped scenario name (see `gazetable twin scenarios`) or a .toml file."),
    out: Path = typer.Option(..., "--out", help="Session folder to create (must be empty or absent)."),
    seed: int = typer.Option(0, help="Seed of the child's looks, lighting and blinks."),
    seconds: float = typer.Option(None, help="Length to render (default: the scenario's duration)."),
    fps: float = typer.Option(None, help="Frames per second (default: the scenario's)."),
    rig: Path = typer.Option(None, help="Rig file (default: the built-in twin table)."),
    codec: str = typer.Option("MJPG", help="MJPG (quality 95) or FFV1 (lossless)."),
    ids: bool = typer.Option(True, help="Also store per-pixel id buffers as <sensor>.ids/NNNNNN.png."),
    identity: str = typer.Option(None, help=f"The child's face, one of {list(IDENTITIES)} (default: the scenario's)."),
    relief: float = typer.Option(None, help=f"Depth relief of the face (default {DEPTH_GAIN})."),
) -> None:
    """Pre-render SCENARIO into a recorded session that `gazetable replay` and benchmarks read."""
    r = _rig(rig)
    try:
        sc = load_scenario(scenario, rig=r)
    except ScenarioError as exc:
        typer.echo(f"error: {exc}", err=True)
        raise typer.Exit(2)
    if codec not in ("MJPG", "FFV1"):
        typer.echo(f"error: --codec {codec!r}: expected MJPG or FFV1", err=True)
        raise typer.Exit(2)
    with Progress(f"rendering {sc.name} seed {seed}", log=logger) as bar:
        try:
            path = render_session(sc, out, rig=r, seed=seed, seconds=seconds, fps=fps, codec=codec, with_ids=ids,
                                  progress=bar.update, identity=identity, depth_gain=relief)
        except (FileExistsError, ValueError, OSError) as exc:
            typer.echo(f"error: {exc}", err=True)
            raise typer.Exit(2)
    typer.echo(f"{path}")


@app.command("scenarios")
def scenarios_cmd(rig: Path = typer.Option(None, help="Rig file to validate against (default: built-in).")) -> None:
    """List the shipped scenarios."""
    r = _rig(rig)
    for name in scenario_names():
        try:
            sc = load_scenario(name, rig=r)
            typer.echo(f"{name:14s} {sc.duration_s:5.0f} s  {sc.description}")
        except ScenarioError as exc:
            typer.echo(f"{name:14s} invalid for this rig: {exc}")


@app.command("cache")
def cache_cmd(
    scenario: str = typer.Argument("demo", help="Scenario name or .toml file."),
    seed: int = typer.Option(0, help="Seed."),
    seconds: float = typer.Option(None, help="Length (default: the scenario's)."),
    fps: float = typer.Option(None, help="Frames per second (default: the scenario's)."),
    rig: Path = typer.Option(None, help="Rig file (default: built-in)."),
    identity: str = typer.Option(None, help=f"The child's face, one of {list(IDENTITIES)} (default: the scenario's)."),
    relief: float = typer.Option(None, help=f"Depth relief of the face (default {DEPTH_GAIN})."),
) -> None:
    """Pre-render SCENARIO once into the data directory (reused while nothing changed); print its folder.

    E.g. ``gazetable demo --replay "$(gazetable twin cache demo)"`` loops a pre-rendered demo.
    """
    r = _rig(rig)
    with Progress(f"rendering {scenario} seed {seed} (cached)", log=logger) as bar:
        try:
            path = cached_session(scenario, rig=r, seed=seed, seconds=seconds, fps=fps, identity=identity,
                                  depth_gain=relief, progress=bar.update)
        except (ScenarioError, ValueError, OSError) as exc:
            typer.echo(f"error: {exc}", err=True)
            raise typer.Exit(2)
    typer.echo(str(path))
