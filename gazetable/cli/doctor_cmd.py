"""``gazetable doctor [--config F] [--json]``: open every configured device for a few seconds and
check everything a session needs; exit 0 only when no row fails.

The devices run through the service's own drivers and capture threads (so stop the service
first: it holds them); the frames' stamps give the rate and drops, a few kept frames the size,
exposure, face and depth rows (``service/doctor/sensors.py``); then the event box's echo, Zenoh,
model, data directory, groups, clock and rig (``service/doctor/checks.py``).
"""

from __future__ import annotations

import contextlib
import json
import logging
import threading
import time
from pathlib import Path
from typing import Optional

import typer
from rich.console import Console
from rich.markup import escape
from rich.table import Table

from gazetable.cli.compose import WiringError, build_devices, device_serials, eventbox_url, sensor_ids_for
from gazetable.core.models import ModelError, model_path, verify_model
from gazetable.core.rig import Rig, RigError
from gazetable.core.types import Frame
from gazetable.drivers.capture import CaptureThread, failed_to_open
from gazetable.service.config import Config, ConfigError, load_config
from gazetable.service.doctor import checks
from gazetable.service.doctor.report import Report, Row, failed, warned
from gazetable.service.doctor.sensors import (Expected, SensorStats, depth_valid, expected_streams, exposure,
                                              faces_found, rate_and_drops, sensor_rows, table_mask)

logger = logging.getLogger(__name__)
console = Console(soft_wrap=True)

SAMPLE_EVERY_S = 0.5  # frames kept per sensor for the image checks
MAX_SAMPLES = 8
FIRST_FRAME_S = 60.0  # the longest wait for a device still opening (an OAK boots for seconds, the twin builds its scene)


class FrameProbe:
    """The capture threads' sink: every stamp, and a frame every half second per sensor."""

    def __init__(self, sensor_ids: list[str]) -> None:
        self._lock = threading.Lock()
        self.stamps: dict[str, list[int]] = {s: [] for s in sensor_ids}
        self.samples: dict[str, list[Frame]] = {s: [] for s in sensor_ids}
        self._last_sample: dict[str, float] = {}

    def sink(self, frame: Frame) -> int:
        now = time.monotonic()
        with self._lock:
            self.stamps.setdefault(frame.sensor_id, []).append(frame.t_ns)
            kept = self.samples.setdefault(frame.sensor_id, [])
            if len(kept) < MAX_SAMPLES and now - self._last_sample.get(frame.sensor_id, -1e9) >= SAMPLE_EVERY_S:
                kept.append(frame)
                self._last_sample[frame.sensor_id] = now
        return 0


def _stats(sid: str, probe: FrameProbe, want: Expected, rig: Rig, health: dict, fourcc: str,
           model: Path | None) -> SensorStats:
    stamps, samples = probe.stamps.get(sid, []), probe.samples.get(sid, [])
    h = health.get(sid)
    if not stamps:
        return SensorStats(sid, 0, problem=h.message if h is not None and h.message else "no frame")
    fps, drops = rate_and_drops(stamps, fps=want.fps)
    shape = samples[0].image_shape[:2] if samples else None
    lumas = [exposure(f.image) for f in samples]
    spec = rig.sensors.get(sid)
    face, face_detail = None, ""
    if spec is not None and spec.role == "face_cam":
        face, face_detail = faces_found(samples, rig, model_path=model) if model is not None else (
            False, "not checked: the model file is missing")
    depth = depth_detail = None
    with_depth = [f for f in samples if f.depth_mm is not None]
    if with_depth and spec is not None:
        mask = table_mask(rig, sid, with_depth[0].depth_mm.shape)
        depth = sum(depth_valid(f.depth_mm, mask) for f in with_depth) / len(with_depth)
        depth_detail = "on the table top" if mask is not None else "(table not in view: whole image)"
    return SensorStats(sid, len(stamps), (shape[1], shape[0]) if shape else None, fps, drops, fourcc,
                       sum(m for m, _ in lumas) / len(lumas) if lumas else None,
                       max(c for _, c in lumas) if lumas else None, face, face_detail, depth, depth_detail or "")


def run_doctor(config: Config, *, seconds: float) -> Report:
    """Every row for ``config``: its devices watched for ``seconds`` after their first frames."""
    rig = config.load_rig()
    devices = build_devices(config, rig=rig)
    ids = sensor_ids_for(config, devices, rig)
    want = expected_streams(config, devices)
    probe = FrameProbe(ids)
    captures = [CaptureThread(d, probe.sink, first_frame_s=FIRST_FRAME_S) for d in devices]
    try:
        deadline = time.monotonic() + FIRST_FRAME_S
        while time.monotonic() < deadline and not all(probe.stamps.get(s) or failed_to_open(captures, s) for s in ids):
            time.sleep(0.05)
        time.sleep(seconds)
        health = {k: v for c in captures for k, v in c.health().items()}
    finally:
        for c in captures:
            c.stop()
    try:
        model: Path | None = model_path(data_dir=config.data_dir)
        verify_model(model)
    except ModelError:
        model = None
    rows: list[Row] = []
    for sid in ids:
        dev = next((d for d, c in zip(devices, config.devices) if sid in {s.sensor_id for s in c.streams}), None)
        rows += sensor_rows(_stats(sid, probe, want[sid], rig, health, getattr(dev, "granted_fourcc", ""), model),
                            want[sid])
    real = checks.has_real_devices(config)
    if config.eventbox is not None:
        with contextlib.ExitStack() as stack:
            url = eventbox_url(config, devices, stack)
            rows.append(checks.eventbox_echo_row(url, baudrate=config.eventbox.baudrate))
    else:
        rows.append(warned("event box", "-", "none configured: trial markers come from the API only",
                                  "`calibrate sync` needs one: add [eventbox] (gazetable devices config writes it)"))
    rows += checks.zenoh_rows(config.zenoh)
    rows += [checks.model_row(config.data_dir), checks.data_dir_row(Path(config.data_dir)),
             checks.groups_row(config), checks.clock_row(real=real)]
    rows += checks.rig_rows(config, rig, serials=device_serials(config), sensor_ids=ids)
    return Report(tuple(rows))


def print_report(report: Report) -> None:
    colour = {"pass": "green", "warn": "yellow", "fail": "red"}
    t = Table(title="gazetable doctor")
    for c in ("", "check", "on", "found", "what to do"):
        t.add_column(c)
    for r in report.rows:
        t.add_row(f"[{colour[r.status]}]{r.status}[/]", r.check, escape(r.subject), escape(r.detail), escape(r.todo))
    console.print(t)
    n = sum(r.status == "fail" for r in report.rows)
    console.print("[green]ready[/]" if report.ok else f"[red]{n} check(s) failed[/]")


def register(app: typer.Typer) -> None:
    @app.command("doctor")
    def doctor(config_file: Optional[Path] = typer.Option(None, "--config", "-c", help="Config TOML (default: twin)."),
               seconds: float = typer.Option(3.0, "--seconds", min=0.5, help="How long to watch the devices."),
               as_json: bool = typer.Option(False, "--json", help="Print the rows as JSON.")) -> None:
        """Check this table: every device, the event box, Zenoh, model, data directory, groups, clock and rig."""
        try:
            config = load_config(config_file)
            report = run_doctor(config, seconds=seconds)
        except (ConfigError, RigError, WiringError) as exc:
            if as_json:
                print(json.dumps(Report((failed("config", str(config_file or "default"), str(exc),
                                                "fix the config: gazetable config check FILE"),)).to_dict()))
            else:
                console.print(f"[red]gazetable doctor: {escape(str(exc))}[/]")
            raise typer.Exit(2) from None
        if as_json:
            print(json.dumps(report.to_dict()))
        else:
            print_report(report)
        raise typer.Exit(0 if report.ok else 1)
