"""``gazetable calibrate sync``: measure every sensor's latency with the event box's LED flash.

The configured devices (the twin among them) and the event box are opened through the
service's own drivers; ``calibration/sync.py`` flashes, fits the box's clock and measures. The
rig the config names (or ``--out``) gets each sensor's latency, spread, flash count, date and
the serial of the device measured, written whole; the synchronizer of ``gazetable run`` then
subtracts the latencies from every frame stamp. When any sensor could not be measured nothing
is written and the table says why.
"""

from __future__ import annotations

import contextlib
import datetime as _dt
import json
import logging
from pathlib import Path
from typing import Optional

import typer
from rich.console import Console
from rich.markup import escape
from rich.table import Table

from gazetable.calibration.errors import CalibrationError
from gazetable.calibration.sync import SyncPlan, SyncResult, measure_sync, rig_with_latencies
from gazetable.calibration.sync_box import BoxLink
from gazetable.cli.compose import WiringError, build_devices, device_serials, eventbox_url, sensor_ids_for
from gazetable.core.rig import RigError, save_rig
from gazetable.service.config import ConfigError, load_config

logger = logging.getLogger(__name__)
console = Console(stderr=True)


def _table(result: SyncResult) -> Table:
    t = Table(title=f"sensor latencies ({len(result.flashes)} flashes of {result.flash_ms} ms)")
    for c in ("sensor", "latency ms", "spread ms", "flashes seen", "frames", "problem / what to do"):
        t.add_column(c)
    for sid, s in sorted(result.sensors.items()):
        lat = s.latency
        t.add_row(sid, "-" if lat is None else f"{lat.offset_ns / 1e6:.1f}",
                  "-" if lat is None else f"{lat.spread_ns / 1e6:.1f}", "-" if lat is None else str(lat.flashes_used),
                  str(s.frames), f"[red]{escape(s.problem)}[/]" if s.problem else "ok")
    return t


def result_dict(result: SyncResult) -> dict[str, object]:
    return {"ok": result.ok, "flash_ms": result.flash_ms, "flashes": len(result.flashes),
            "clock": result.clock.to_dict(),
            "sensors": {sid: {"latency_ms": None if s.latency is None else s.latency.offset_ns / 1e6,
                              "spread_ms": None if s.latency is None else s.latency.spread_ns / 1e6,
                              "flashes_used": 0 if s.latency is None else s.latency.flashes_used,
                              "frames": s.frames, "problem": s.problem} for sid, s in result.sensors.items()}}


def register(app: typer.Typer) -> None:
    @app.command("sync")
    def sync_cmd(config_file: Path = typer.Option(..., "--config", "-c", help="Service config (the devices and the event box)."),
                 out: Optional[Path] = typer.Option(None, "--out", help="Rig file to write (default: the config's rig)."),
                 flashes: int = typer.Option(16, "--flashes", min=3, help="Flashes measured (after 4 that locate the LED)."),
                 min_rise: float = typer.Option(40.0, "--min-rise", help="Brightness rise (0-255) that counts as lit."),
                 seed: int = typer.Option(0, "--seed", help="Seed of the random gaps between flashes."),
                 as_json: bool = typer.Option(False, "--json", help="Also print the result as JSON (last line).")) -> None:
        """Flash the event box's LED in view of every camera, measure each sensor's latency, store it in the rig.

        Put the box where every camera (and the table camera) sees its LED, then run this with
        the service stopped (it opens the devices itself).
        """
        try:
            cfg = load_config(config_file)
            rig = cfg.load_rig()
            target = out or cfg.rig
            if target is None:
                raise CalibrationError("the config uses the embedded default rig",
                                       todo="pass --out rig.toml and set `rig = \"rig.toml\"` in the config")
            if cfg.eventbox is None:
                raise CalibrationError("the config has no [eventbox]",
                                       todo="add [eventbox] url = \"/dev/gazetable-eventbox\" (gazetable devices config "
                                            "writes it)")
            fps = max((s.fps for d in cfg.devices for s in d.streams), default=30.0)
            plan = SyncPlan(fps=fps, flashes=flashes, min_rise=min_rise, seed=seed)
            devices = build_devices(cfg, rig=rig, twin_skip_late=False)
            ids = sensor_ids_for(cfg, devices, rig)
            with contextlib.ExitStack() as stack:
                url = eventbox_url(cfg, devices, stack)
                with BoxLink(url, baudrate=cfg.eventbox.baudrate) as box:
                    with console.status("flashing the event box's LED...") as status:
                        result = measure_sync(devices, box, sensor_ids=ids, plan=plan,
                                              progress=lambda m: status.update(m))
        except (CalibrationError, ConfigError, RigError, WiringError, OSError, ValueError) as exc:
            what, todo = (exc.what, exc.todo) if isinstance(exc, CalibrationError) else (str(exc), "fix the above")
            console.print(f"[bold red]calibrate sync: {escape(what)}[/]\n[yellow]What to do:[/] {escape(todo)}")
            raise typer.Exit(2) from None
        console.print(_table(result))
        clk = result.clock
        console.print(f"event box clock: host - box {clk.offset_ns / 1e9:+.4f} s, drift {clk.drift_ppm:+.0f} ppm, "
                      f"command delay spread {clk.jitter_ns / 1e6:.2f} ms, ping round trip p50 {clk.rtt_p50_ns / 1e6:.1f} ms")
        if as_json:
            print(json.dumps(result_dict(result)))
        if not result.ok:
            console.print("[red]nothing written: every sensor must be measured[/]")
            raise typer.Exit(1)
        date = _dt.datetime.now(_dt.timezone.utc).date().isoformat()
        save_rig(rig_with_latencies(rig, result, date=date, serials=device_serials(cfg)), target)
        console.print(f"latencies written to [bold]{target}[/]; `gazetable run` applies them to every frame")
