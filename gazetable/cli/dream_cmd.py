"""``gazetable import-dream FILE`` and ``gazetable export SESSION --format dream|csv``."""

from __future__ import annotations

import logging
from pathlib import Path
from typing import Any, Optional

import typer

from gazetable.core.progress import Progress
from gazetable.core.rig import RigError, default_rig, load_rig
from gazetable.core.types import AttentionEstimate, GazeRay
from gazetable.drivers.dream import DreamError, dream_transform
from gazetable.drivers.dream_session import (GazeSessionError, export_csv, export_dream,
                                             import_dream, load_gaze_session)

logger = logging.getLogger(__name__)


def _fail(msg: str) -> None:
    typer.echo(f"error: {msg}", err=True)
    raise typer.Exit(2)


def import_dream_cmd(
    file: Path = typer.Argument(..., help="A DREAM JSON session file."),
    out: Path = typer.Option(..., "--out", "-o", help="Folder of the gaze session to write."),
    schema: Optional[Path] = typer.Option(None, help="DREAM JSON Schema to validate against "
                                          "(format checking on; a tz-less date is accepted)."),
    sensor: str = typer.Option("oak_child", help="Rig sensor whose camera frame DREAM uses."),
    axes: str = typer.Option("opencv", help="DREAM axes: opencv, or kinect (x left, y up)."),
    rig: Optional[Path] = typer.Option(None, help="Rig file (default: the built-in rig)."),
) -> None:
    """Turn a DREAM session into a replayable gaze session in the table frame."""
    if axes not in ("opencv", "kinect"):
        _fail(f"--axes: {axes!r} is not opencv or kinect")
    try:
        r = load_rig(rig) if rig else default_rig()
        T = dream_transform(rig=r, sensor_id=sensor, axes=axes)  # type: ignore[arg-type]
        with Progress(f"importing {file.name}", unit="rays", log=logger) as bar:
            path = import_dream(file, out, T_table_dream=T, schema_path=schema, progress=bar.update)
    except (DreamError, RigError) as exc:
        _fail(str(exc))
    s = load_gaze_session(path)
    seen = sum(1 for g in s.rays if g.source != "none")
    typer.echo(f"imported {file}: {len(s.rays)} frames at {s.frame_rate:.2f} fps "
               f"({seen} with gaze) into {path}")


def _from_store(session_id: int, config: Optional[Path]
                ) -> tuple[list[GazeRay], list[AttentionEstimate], dict[str, Any], dict[str, str]]:
    from gazetable.service.config import ConfigError, load_config
    from gazetable.service.store import Store, StoreError
    from gazetable.service.store.store import DB_NAME
    try:
        data_dir = Path(load_config(config).data_dir)
    except ConfigError as exc:
        _fail(str(exc))
    db = data_dir / DB_NAME
    if not db.is_file():
        _fail(f"session {session_id}: no database at {db}")
    try:
        with Store(db, readonly=True) as store:
            detail = store.session(session_id)
            if detail is None:
                _fail(f"session {session_id} does not exist in {db}")
            rays, att = store.gaze_samples(session_id), store.attention(session_id)
            labels = {o.object_id: o.label for o in store.objects(session_id) if o.label}
    except StoreError as exc:
        _fail(f"{db}: {exc}")
    assert detail is not None
    meta = {"task": "gazetable", "participant": {"id": int(session_id)},
            "date": str(detail.get("started") or ""), "condition": None}
    return rays, att, meta, labels


def export_cmd(
    session: str = typer.Argument(..., help="A session id in the store, or a gaze session folder."),
    fmt: str = typer.Option("dream", "--format", "-f", help="dream or csv."),
    out: Optional[Path] = typer.Option(None, "--out", "-o", help="Output file."),
    dream_version: str = typer.Option("1.1", help="DREAM version to write: 1.1 or 1.0."),
    schema: Optional[Path] = typer.Option(None, help="Validate the DREAM output against it."),
    config: Optional[Path] = typer.Option(None, "--config", "-c", help="Service config (TOML)."),
) -> None:
    """Write a session as DREAM JSON or CSV (gaze samples in the table frame)."""
    if fmt not in ("dream", "csv"):
        _fail(f"--format: {fmt!r} is not dream or csv")
    if dream_version not in ("1.0", "1.1"):
        _fail(f"--dream-version: {dream_version!r} is not 1.0 or 1.1")
    folder = Path(session)
    skeleton, T, frame_rate = None, dream_transform(), None
    if folder.is_dir():
        try:
            gs = load_gaze_session(folder)
        except GazeSessionError as exc:
            _fail(str(exc))
        rays, att, meta, labels = gs.rays, [], gs.meta, {}
        skeleton, T, frame_rate = gs.skeleton, gs.T_table_source, gs.frame_rate
        name = folder.name
    elif session.isdigit():
        rays, att, meta, labels = _from_store(int(session), config)
        name = f"session{session}"
    else:
        _fail(f"session {session!r}: not a session id nor a gaze session folder")
    if not rays:
        _fail(f"session {session}: has no gaze samples to export")
    target = out or Path(f"{name}.{'json' if fmt == 'dream' else 'csv'}")
    try:
        if fmt == "csv":
            with Progress(f"exporting {session} to {target}", unit="rows", log=logger) as bar:
                export_csv(rays, target, attention=att, labels=labels, progress=bar.update)
        else:
            export_dream(rays, target, T_table_dream=T, skeleton_table=skeleton, meta=meta,
                         frame_rate=frame_rate, version=dream_version, schema_path=schema)
    except (DreamError, OSError) as exc:
        _fail(str(exc))
    typer.echo(f"exported {len(rays)} samples of {session} to {target}")


def register(app: typer.Typer) -> None:
    app.command("import-dream")(import_dream_cmd)
    app.command("export")(export_cmd)
