"""``gazetable robot``: the reference robot client (captions, and joint-attention trials)."""

from __future__ import annotations

import logging
import signal
import threading
import time
from pathlib import Path
from typing import Any

import typer

from gazetable.robot.bus import RobotBus
from gazetable.robot.speech import Speaker, make_backend
from gazetable.robot.trials import TrialRunner, TrialScriptError, load_script

logger = logging.getLogger(__name__)
SPOKEN_KINDS = ("fixation", "eye_contact")


def robot(
    table: str = typer.Option("table1", help="Table id (the <table> of gazetable/<table>/...)."),
    connect: list[str] = typer.Option(["tcp/127.0.0.1:7447"], help="Zenoh endpoint(s) of gazetable or a router."),
    mode: str = typer.Option("peer", help="Zenoh mode: peer (direct to the table) or client (through a router)."),
    speech: str = typer.Option("print", help="Speech back end: print, espeak or command."),
    speech_command: str = typer.Option(None, help="Command template for --speech command, with {text}."),
    voice: str = typer.Option("en", help="espeak-ng voice (the caption language is gazetable's templates)."),
    wav_dir: Path = typer.Option(None, help="With espeak: write each sentence to NNNN.wav here instead of playing."),
    repeat_s: float = typer.Option(10.0, help="Do not say the same sentence again within this many seconds."),
    quiet: bool = typer.Option(False, help="Say nothing (still runs trials and logs)."),
    captions: bool = typer.Option(True, help="Say what the child looks at (fixation and eye-contact captions)."),
    trials: Path = typer.Option(None, help="Trial script (TOML); run its trials, then exit."),
    log_csv: Path = typer.Option(None, help="Write one line per trial here (CSV)."),
    wait_s: float = typer.Option(60.0, help="How long to wait for gazetable to come up."),
    duration_s: float = typer.Option(0.0, help="Without --trials: stop after this many seconds (0 = until Ctrl-C)."),
) -> None:
    """Speak what the child looks at and run joint-attention trials over gazetable's Zenoh interface."""
    try:
        if mode not in ("peer", "client"):
            raise ValueError(f"--mode: {mode!r} is not peer or client")
        script = load_script(trials) if trials else None
        backend = make_backend(speech, voice=voice, wav_dir=wav_dir, command=speech_command)
    except (TrialScriptError, ValueError) as exc:
        typer.echo(f"error: {exc}", err=True)
        raise typer.Exit(2)
    speaker = Speaker(backend, repeat_s=repeat_s, quiet=quiet)
    stop = threading.Event()

    def on_term(*_: object) -> None:
        stop.set()
        if script is not None:  # trials (and the wait for gazetable) block: end them like Ctrl-C
            raise KeyboardInterrupt
    signal.signal(signal.SIGTERM, on_term)

    def on_episode(ep: dict[str, Any]) -> None:
        if captions and ep.get("kind") in SPOKEN_KINDS and ep.get("caption"):
            speaker.say(str(ep["caption"]))

    try:
        with RobotBus(table=table, connect=connect, mode=mode, open_timeout_s=wait_s) as bus:
            bus.on("episodes", on_episode)
            if not bus.wait_alive(0.5):
                logger.info("waiting up to %.0f s for gazetable on table %s at %s", wait_s, table, connect)
            if not bus.wait_alive(wait_s):
                typer.echo(f"error: gazetable on table {table!r} not seen at {connect} within {wait_s:.0f} s", err=True)
                raise typer.Exit(3)
            if script is not None:
                results = TrialRunner(bus, speaker, script, log_csv=log_csv).run()
                ok = sum(r.success for r in results)
                typer.echo(f"{ok}/{len(results)} trials succeeded")
            else:
                end = time.monotonic() + duration_s if duration_s > 0 else float("inf")
                try:
                    while not stop.is_set() and time.monotonic() < end:
                        stop.wait(0.2)
                except KeyboardInterrupt:
                    pass
            speaker.close()
            if bus.decoder.malformed_total:
                typer.echo(f"ignored {bus.decoder.malformed_total} malformed messages: {bus.decoder.malformed}")
    except ConnectionError as exc:
        typer.echo(f"error: {exc}", err=True)
        raise typer.Exit(3)
    except KeyboardInterrupt:  # Ctrl-C, or SIGTERM with a trial script: the bus is closed, the log written
        typer.echo("interrupted", err=True)
        raise typer.Exit(130) from None


def register(app: typer.Typer) -> None:
    app.command("robot")(robot)


def main() -> None:
    logging.basicConfig(level=logging.INFO, format="%(levelname)s %(name)s: %(message)s")
    typer.run(robot)
