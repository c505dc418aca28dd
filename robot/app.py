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
from gazetable.robot.pose import PoseSender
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
    pose_hz: float = typer.Option(10.0, help="Send the head pose (robot/pose) this often (0: not at all)."),
    rest_mm: str = typer.Option(None, help="X,Y,Z: the rig's robot target (default: from the first objects message)."),
    head_offset_mm: str = typer.Option("0,0,0", help="DX,DY,DZ: the head's position from rest (table frame)."),
    head_yaw_deg: float = typer.Option(0.0, help="Head yaw from facing the child (+ the robot's left)."),
    head_pitch_deg: float = typer.Option(0.0, help="Head pitch (+ up)."),
) -> None:
    """Speak what the child looks at and run joint-attention trials over gazetable's Zenoh interface."""
    try:
        if mode not in ("peer", "client"):
            raise ValueError(f"--mode: {mode!r} is not peer or client")
        script = load_script(trials) if trials else None
        backend = make_backend(speech, voice=voice, wav_dir=wav_dir, command=speech_command)
        rest = _triple("--rest-mm", rest_mm) if rest_mm else None
        offset = _triple("--head-offset-mm", head_offset_mm)
        pose = PoseSender(lambda m: None, rate_hz=pose_hz, rest_mm=rest, offset_mm=offset, yaw_deg=head_yaw_deg,
                          pitch_deg=head_pitch_deg) if pose_hz > 0 else None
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
            if pose is not None:
                pose.publish = lambda m: bus.publish("robot/pose", m)
                bus.on("objects", pose.on_objects)
                pose.start()
            try:
                _serve_robot(bus, speaker, script, stop=stop, where=f"table {table!r} at {connect}", wait_s=wait_s,
                             duration_s=duration_s, log_csv=log_csv)
            finally:
                if pose is not None:
                    pose.stop()
            speaker.close()
            if pose is not None:
                typer.echo(f"sent {pose.sent} head poses")
            if bus.decoder.malformed_total:
                typer.echo(f"ignored {bus.decoder.malformed_total} malformed messages: {bus.decoder.malformed}")
    except ConnectionError as exc:
        typer.echo(f"error: {exc}", err=True)
        raise typer.Exit(3)
    except KeyboardInterrupt:  # Ctrl-C, or SIGTERM with a trial script: the bus is closed, the log written
        typer.echo("interrupted", err=True)
        raise typer.Exit(130) from None


def _serve_robot(bus: RobotBus, speaker: Speaker, script: Any, *, stop: threading.Event, where: str, wait_s: float,
                 duration_s: float, log_csv: Path | None) -> None:
    """Wait for gazetable, then run the trial script, or speak captions until stopped."""
    if not bus.wait_alive(0.5):
        logger.info("waiting up to %.0f s for gazetable on %s", wait_s, where)
    if not bus.wait_alive(wait_s):
        typer.echo(f"error: gazetable on {where} not seen within {wait_s:.0f} s", err=True)
        raise typer.Exit(3)
    if script is not None:
        results = TrialRunner(bus, speaker, script, log_csv=log_csv).run()
        ok = sum(r.success for r in results)
        typer.echo(f"{ok}/{len(results)} trials succeeded")
        return
    end = time.monotonic() + duration_s if duration_s > 0 else float("inf")
    try:
        while not stop.is_set() and time.monotonic() < end:
            stop.wait(0.2)
    except KeyboardInterrupt:
        pass


def _triple(option: str, text: str) -> tuple[float, float, float]:
    try:
        x, y, z = (float(v) for v in text.split(","))
    except ValueError:
        raise ValueError(f"{option}: expected three numbers X,Y,Z, got {text!r}") from None
    return x, y, z


def register(app: typer.Typer) -> None:
    app.command("robot")(robot)


def main() -> None:
    logging.basicConfig(level=logging.INFO, format="%(levelname)s %(name)s: %(message)s")
    typer.run(robot)
