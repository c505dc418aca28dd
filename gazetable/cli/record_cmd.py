"""``gazetable record`` (the only writer of raw video) and ``gazetable replay DIR``.

Recording opens each device once to learn what its streams really deliver (a webcam may not
grant the requested size), then captures through the normal capture threads into one queue
that this thread drains into the :class:`SessionWriter`, so the writer has a single user.
"""

from __future__ import annotations

import logging
import signal
import threading
import time
from pathlib import Path
from typing import Optional

import typer

from gazetable.cli.compose import WiringError, build_devices, replay_config
from gazetable.cli.run_cmd import _load, _setup_logging, serve
from gazetable.service.exit_guard import process_guard
from gazetable.core.rig import RigError
from gazetable.drivers.base import Device, DeviceError, StreamInfo
from gazetable.drivers.capture import CaptureThread, FrameQueue
from gazetable.drivers.session_format import SessionWriter
from gazetable.service.config import Config

logger = logging.getLogger(__name__)


def _probe(devices: list[Device]) -> list[StreamInfo]:
    streams: list[StreamInfo] = []
    for dev in devices:
        try:
            dev.open()
            streams += dev.streams()
        finally:
            dev.close()
    return streams


def record(config: Config, out: Path, *, seconds: float, codec: str = "MJPG") -> dict[str, int]:
    """Record ``seconds`` of every configured device into the session folder ``out``."""
    rig = config.load_rig()
    devices = build_devices(config, rig=rig)
    streams = _probe(devices)
    q = FrameQueue(maxlen=4096)  # generous: encoding may lag the cameras for a moment
    stop = threading.Event()
    old = {s: signal.signal(s, lambda *_: stop.set()) for s in (signal.SIGTERM, signal.SIGINT)}
    writer = SessionWriter(out, rig=rig, streams=streams, codec=codec,  # type: ignore[arg-type]
                           meta={"table_id": config.table_id, "devices": [d.kind for d in config.devices]})
    caps = [CaptureThread(d, q.put) for d in devices]
    try:
        end = time.monotonic() + seconds
        while time.monotonic() < end and not stop.is_set():
            frame = q.get(timeout_s=0.1)
            if frame is not None:
                writer.write(frame)
            elif all(c.ended for c in caps):
                break
    finally:
        for c in caps:
            c.stop()
        while (frame := q.get(timeout_s=0)) is not None:
            writer.write(frame)
        writer.close()
        for s, h in old.items():
            signal.signal(s, h)
    if q.dropped:
        logger.warning("recording dropped %d frames (encoding too slow)", q.dropped)
    return writer.frame_counts()


def register(app: typer.Typer) -> None:
    @app.command("record")
    def record_cmd(config_file: Optional[Path] = typer.Option(None, "--config", "-c", help="Config TOML (default: twin)."),
                   out: Path = typer.Option(..., "--out", "-o", help="New session folder to write."),
                   seconds: float = typer.Option(10.0, "--seconds", min=0.1, help="How long to record."),
                   lossless: bool = typer.Option(False, "--lossless", help="FFV1 instead of MJPG quality 95."),
                   log_level: str = typer.Option("INFO", "--log-level")) -> None:
        """Record raw video, depth and timestamps of every device (the only command that stores video)."""
        _setup_logging(log_level)
        cfg = _load(config_file)
        try:
            counts = record(cfg, out, seconds=seconds, codec="FFV1" if lossless else "MJPG")
        except (RigError, WiringError, DeviceError, FileExistsError, ValueError, OSError) as exc:
            typer.echo(f"gazetable record: {exc}", err=True)
            raise typer.Exit(2) from None
        typer.echo(f"{out}: " + ", ".join(f"{k} {v} frames" for k, v in counts.items()))

    @app.command("replay")
    def replay_cmd(session: Path = typer.Argument(..., help="A recorded session folder, or a gaze session folder."),
                   config_file: Optional[Path] = typer.Option(None, "--config", "-c", help="Config TOML (data dir, rig)."),
                   fast: bool = typer.Option(False, "--fast", help="As fast as possible, not at recorded timing."),
                   loop: bool = typer.Option(False, "--loop", help="Start again at the end."),
                   seconds: Optional[float] = typer.Option(None, "--seconds", help="Stop after this long."),
                   no_analysis: bool = typer.Option(False, "--no-analysis", help="Capture and store only."),
                   bus: bool = typer.Option(False, "--bus", help="Also publish on Zenoh (config [zenoh])."),
                   web: bool = typer.Option(False, "--web", help="Also serve the dashboard and the pages (config [web])."),
                   log_level: str = typer.Option("INFO", "--log-level")) -> None:
        """Run the daemon on a recorded session, or on a gaze session from ``import-dream`` (its rays
        drive attention and episodes); results go to the store like a live session, with a summary."""
        _setup_logging(log_level)
        if not (session / "manifest.json").is_file():
            typer.echo(f"gazetable replay: {session}: not a session folder (no manifest.json)", err=True)
            raise typer.Exit(2)
        cfg = replay_config(_load(config_file), session, realtime=not fast, loop=loop)
        raise typer.Exit(serve(cfg, duration_s=seconds, with_bus=bus, with_web=web, with_analysis=not no_analysis,
                               guard=process_guard()))
