"""``gazetable calibrate``: the guided, resumable calibration wizard (composition root side).

Steps: board -> intrinsics -> extrinsics -> verify -> targets (and gaze, per child). Each step
reads images from ``--from DIR`` (see calibration/images.py for the layout) or renders them on
the twin (``--twin``), keeps its results in ``WORK/calibration_state.json`` and is skipped when
done, so ``gazetable calibrate run`` resumes a half-finished calibration. Solvers live in
``gazetable.calibration``; this module reads files, drives the twin and writes the store.
"""

from __future__ import annotations

import dataclasses
import datetime as _dt
import json
import logging
from pathlib import Path
from typing import Optional

import numpy as np
import typer
from rich.console import Console
from rich.panel import Panel
from rich.table import Table

from gazetable.calibration.board import BoardSpec, write_board_pdf
from gazetable.calibration.detect import BoardDetector
from gazetable.calibration.errors import CalibrationError
from gazetable.calibration.gaze_model import GazeModelParams
from gazetable.calibration.gaze_procedure import (calibrate_gaze, compare_fits, default_gaze_targets,
                                                  simulate_recording)
from gazetable.calibration.images import (detect_folder, load_depth, load_gaze_recordings, save_gaze_recording,
                                          save_view_images)
from gazetable.calibration.intrinsics import calibrate_intrinsics, coverage_advice, coverage_grid
from gazetable.calibration.plan import TARGET_INSTRUCTIONS, aim_from_rig, capture_plan, locate_targets
from gazetable.calibration.posegraph import connectivity
from gazetable.calibration.solve import RigSolution, rig_from_solution, solve_rig
from gazetable.calibration.state import WizardState
from gazetable.calibration.stills import STILL_SCALE, cameras_for_views
from gazetable.calibration.verify import bundle_from_rig, checks_summary, depth_checks, plot_top_view, verify
from gazetable.cli.calibrate_capture import StillGrabber, capture_view, render_stills, twin_plan
from gazetable.core.rig import Rig, RigError, default_rig, load_rig, save_rig

logger = logging.getLogger(__name__)
console = Console()
app = typer.Typer(help="Calibrate the table: board, intrinsics, extrinsics, verify, targets, gaze.",
                  no_args_is_help=True, add_completion=False)

WorkOpt = typer.Option(Path("calibration_work"), "--work", help="Work folder (state, rig, report).")
RigOpt = typer.Option(None, "--rig", help="The configured rig (sensor ids, roles); default: the embedded rig.")
FromOpt = typer.Option(None, "--from", help="Recorded images: DIR/<sensor>/<view>.png (non-interactive).")
TwinOpt = typer.Option(False, "--twin", help="Render the views on the twin (ground truth = --rig).")
SeedOpt = typer.Option(0, "--seed", help="Twin seed.")
BoardOpt = typer.Option(None, "--board", help="TOML file with a [board] table (squares_x, ..., dictionary).")
StoreOpt = typer.Option(None, "--store", help="Database (gazetable.db) to record the calibration in.")


def _fail(exc: Exception) -> None:
    if isinstance(exc, CalibrationError):
        console.print(Panel(f"[bold red]{exc.what}[/]\n[yellow]What to do:[/] {exc.todo}",
                            title=f"calibration stopped{' - ' + exc.sensor if exc.sensor else ''}"))
    else:
        console.print(Panel(f"[bold red]{exc}[/]", title="calibration stopped"))
    raise typer.Exit(2)


def _board(path: Optional[Path]) -> BoardSpec:
    if path is None:
        return BoardSpec()
    import tomllib
    try:
        data = tomllib.loads(path.read_text(encoding="utf-8"))
    except (OSError, tomllib.TOMLDecodeError) as exc:
        raise CalibrationError(f"{path}: cannot read board file ({exc})", todo="fix or omit --board") from None
    return BoardSpec.from_dict(data.get("board", {}), source=f"{path}: [board]")


def _table(title: str, columns: tuple[str, ...]) -> Table:
    table = Table(title=title)
    for c in columns:
        table.add_column(c)
    return table


def _rig(path: Optional[Path]) -> Rig:
    return load_rig(path) if path else default_rig()


def twin_capture(rig: Rig, spec: BoardSpec, dst: Path, *, seed: int, kinds: tuple[str, ...],
                 still_scale: float = STILL_SCALE) -> Path:
    """Render the capture plan (and the robot target view) through the twin rig into ``dst``;
    the depth units' colour as stills at ``still_scale`` x the stream."""
    todo = twin_plan(rig, spec, seed=seed, kinds=kinds)
    with console.status(f"rendering {len(todo)} placements on the twin..."):
        render_stills(rig, spec, todo, dst, seed=seed, still_scale=still_scale)
    return dst


def _source(state: WizardState, rig: Rig, src: Optional[Path], twin: bool, seed: int, kinds: tuple[str, ...]) -> Path:
    if twin:
        return twin_capture(rig, state.board, state.work_dir / "twin_images", seed=seed, kinds=kinds)
    if src is None:
        raise CalibrationError("no image source", todo="pass --from DIR (recorded views) or --twin")
    return src


def _collect(state: WizardState, rig: Rig, src: Path, kinds: tuple[str, ...]) -> None:
    views, missed = detect_folder(src, BoardDetector(state.board), sorted(rig.sensors), kinds=kinds)
    state.add_views(views)
    state.save()
    for sid, vids in sorted(missed.items()):
        console.print(f"[yellow]{sid}: no board in {len(vids)} image(s): {', '.join(vids[:6])}[/]")


def step_intrinsics(state: WizardState, rig: Rig) -> dict[str, object]:
    """Per-webcam corner coverage and a lens fit (the depth units' lenses come from the device)."""
    table = _table("intrinsics", ("sensor", "views", "rejected", "fx", "fy", "RMS px", "coverage"))
    summary: dict[str, object] = {}
    for sid, s in sorted(rig.sensors.items()):
        if s.role != "face_cam":
            table.add_row(sid, str(len(state.views_of(sensor=sid))), "-", f"{s.camera.fx:.1f}", f"{s.camera.fy:.1f}",
                          "-", "stored device calibration")
            continue
        own = state.views_of(sensor=sid)
        res = calibrate_intrinsics(own, spec=state.board, sensor_id=sid,
                                   image_size=(s.camera.width, s.camera.height), guess=s.camera)
        advice = coverage_advice(coverage_grid(own, image_size=(s.camera.width, s.camera.height))) or "complete"
        table.add_row(sid, str(len(res.used)), str(len(res.rejected)), f"{res.camera.fx:.1f}", f"{res.camera.fy:.1f}",
                      f"{res.rms_px:.3f}", advice)
        summary[sid] = {"fx": res.camera.fx, "fy": res.camera.fy, "cx": res.camera.cx, "cy": res.camera.cy,
                        "dist": list(res.camera.dist), "rms_px": res.rms_px, "rejected": res.rejected}
    console.print(table)
    return summary


def _solve(state: WizardState, rig: Rig, src: Optional[Path]) -> RigSolution:
    # The depth units' stored lens at the size of their views (stills or stream; another aspect is refused).
    devices = cameras_for_views({sid: s.camera for sid, s in rig.sensors.items() if s.role != "face_cam"},
                                state.views)
    webcams = {sid: (s.camera.width, s.camera.height) for sid, s in rig.sensors.items() if s.role == "face_cam"}
    conn = connectivity(state.views, sorted(rig.sensors))
    if not conn.ok:
        raise CalibrationError(f"sensor(s) {conn.unconnected} not yet linked to the table frame",
                               sensor=",".join(conn.unconnected), todo="; ".join(conn.advice))
    guesses = {sid: s.camera for sid, s in rig.sensors.items()}
    # The depth units' depth of the anchor view (the bare table top) fixes the table plane.
    table_depth = {}
    for sid in devices:
        d = load_depth(src, sid, "table") if src is not None else None
        if d is not None:
            table_depth[sid] = d
    if not table_depth:
        console.print("[yellow]no depth of the table top (table.depth.png): the table plane comes from the "
                      "anchor board only, which is less accurate[/]")
    with console.status("joint refinement (bundle adjustment)..."):
        return solve_rig([v for v in state.views if v.view_id not in ("robot", "therapist")], spec=state.board,
                         device_cameras=devices, webcam_sizes=webcams, guesses=guesses, table_depth_mm=table_depth)


def step_extrinsics(state: WizardState, rig: Rig, src: Optional[Path]) -> dict[str, object]:
    sol = _solve(state, rig, src)
    save_rig(out := rig_from_solution(rig, sol), path := state.work_dir / "rig.toml")
    table = _table("extrinsics (table frame)", ("sensor", "position mm", "RMS before px", "RMS after px"))
    for sid, s in sorted(out.sensors.items()):
        table.add_row(sid, "(" + ", ".join(f"{x:.0f}" for x in s.T_table_sensor.t) + ")",
                      f"{sol.bundle.rms_before_px[sid]:.2f}", f"{sol.bundle.rms_after_px[sid]:.2f}")
    console.print(table, *(f"[yellow]{n}[/]" for n in sol.notes), sep="\n")  # e.g. table edges not used
    console.print(f"rig written to [bold]{path}[/]")
    return {"rig": str(path), "rms_px": sol.bundle.rms_after_px}


def step_verify(state: WizardState, src: Optional[Path]) -> dict[str, object]:
    rig = load_rig(state.work_dir / "rig.toml")
    bundle = bundle_from_rig(rig)
    bundle.cameras = cameras_for_views(bundle.cameras, state.views)  # the rig keeps the stream's lens
    depth_res = depth_checks(state.views, rig, state.board,
                             depth_for=lambda sid, vid: load_depth(src, sid, vid)) if src is not None else []
    checks = verify(state.views, bundle, state.board, depth=depth_res)
    table = _table("verification", ("sensor", "verdict", "RMS px", "consistency mm", "depth mm", "reason / what to do"))
    colour = {"pass": "green", "warn": "yellow", "fail": "red"}
    for c in checks:
        table.add_row(c.sensor_id, f"[{colour[c.verdict]}]{c.verdict}[/]", f"{c.rms_px:.2f}",
                      "-" if c.consistency_mm is None else f"{c.consistency_mm:.1f}",
                      "-" if c.depth_mm is None else f"{c.depth_mm:.1f}", "; ".join(c.reasons + c.todo) or "ok")
    console.print(table)
    console.print(f"top view: [bold]{plot_top_view(rig, state.work_dir / 'rig_top_view.png')}[/]")
    return checks_summary(checks)


def step_targets(state: WizardState) -> dict[str, object]:
    rig = load_rig(path := state.work_dir / "rig.toml")
    bundle = bundle_from_rig(rig)
    bundle.cameras = cameras_for_views(bundle.cameras, state.views)
    targets = locate_targets(state.views, bundle, state.board, rig=rig)
    found = {v.view_id for v in state.views} & {"robot", "therapist"}
    for tid, t in targets.items():
        how = "measured" if tid in found else "kept from the rig (no view: hold the board there to measure it)"
        console.print(f"{tid}: ({', '.join(f'{x:.0f}' for x in t.position_mm)}) mm  [dim]{how}[/]")
    save_rig(dataclasses.replace(rig, targets=targets), path)
    return {tid: [float(x) for x in t.position_mm] for tid, t in targets.items()}


@app.command("board")
def board_cmd(out: Path = typer.Option(Path("board.pdf"), "--out", help="PDF to write."), board: Optional[Path] = BoardOpt) -> None:
    """Write the ChArUco board as a PDF at exact scale, with its spec on the page."""
    try:
        spec = _board(board)
        write_board_pdf(spec, out)
    except (CalibrationError, OSError) as exc:
        _fail(exc)
    console.print(f"board {spec.squares_x}x{spec.squares_y}, {spec.square_mm:g} mm squares -> [bold]{out}[/]"
                  " (print at 100 %, check the 100 mm ruler)")


def _open_store(store: Path):  # noqa: ANN202 (Store is imported lazily: the store is optional here)
    from gazetable.service.store import Store, StoreError
    try:
        return Store(store)
    except StoreError as exc:
        raise CalibrationError(f"{store}: cannot open the store ({exc})",
                               todo="stop the daemon (it holds the store) or pass another --store") from None


def _record(store: Path, rig_file: Path) -> None:
    """Keep the new rig in the store's calibrations (sessions record the rig they ran with)."""
    from gazetable.core.rig import rig_to_dict
    rig, db = load_rig(rig_file), _open_store(store)
    try:
        cid = db.add_calibration(rig=rig_to_dict(rig), rms_px={sid: s.rms_px for sid, s in rig.sensors.items()},
                                 note=f"gazetable calibrate ({rig.software})")
    finally:
        db.close()
    console.print(f"calibration {cid} recorded in {store}")


def _run_steps(steps: tuple[str, ...], *, work: Path, rig_path: Optional[Path], src: Optional[Path], twin: bool,
               seed: int, board: Optional[Path], redo: bool, store: Optional[Path] = None) -> None:
    try:
        rig = _rig(rig_path)
        state = WizardState.open(work, board=_board(board) if board else None)
        if redo:
            state.forget(steps[0])
        if twin:
            src = _source(state, rig, src, twin, seed, ("table", "seat", "robot"))
        for step in steps:
            if state.is_done(step):
                console.print(f"[dim]{step}: done earlier (use --redo to repeat)[/]")
                continue
            console.rule(step)
            if step in ("intrinsics", "extrinsics", "targets") and src is not None:
                kinds = ("robot", "therapist") if step == "targets" else ("table", "seat")
                _collect(state, rig, src, kinds)
            if step == "intrinsics":
                summary = step_intrinsics(state, rig)
            elif step == "extrinsics":
                summary = step_extrinsics(state, rig, src)
            elif step == "verify":
                summary = step_verify(state, src)
            else:
                summary = step_targets(state)
            state.mark(step, summary)
            if step in ("extrinsics", "targets") and store is not None:
                _record(store, state.work_dir / "rig.toml")
        (state.work_dir / "report.json").write_text(json.dumps(state.done, indent=1, default=str), encoding="utf-8")
    except (CalibrationError, RigError, OSError) as exc:
        _fail(exc)
    console.print(Panel(f"steps done: {', '.join(state.done)}\nrig: {work / 'rig.toml'}", title="calibration"))


def _make_step(step: str) -> None:
    def cmd(work: Path = WorkOpt, rig: Optional[Path] = RigOpt, src: Optional[Path] = FromOpt, twin: bool = TwinOpt,
            seed: int = SeedOpt, board: Optional[Path] = BoardOpt,
            redo: bool = typer.Option(False, "--redo", help="Repeat this step (and forget the later ones)."),
            store: Optional[Path] = StoreOpt) -> None:
        _run_steps((step,), work=work, rig_path=rig, src=src, twin=twin, seed=seed, board=board, redo=redo,
                   store=store)
    cmd.__doc__ = f"Run the {step} step (resumable; reads --from DIR or renders on --twin)."
    app.command(step)(cmd)


for _step in ("intrinsics", "extrinsics", "verify", "targets"):
    _make_step(_step)


@app.command("run")
def run_cmd(work: Path = WorkOpt, rig: Optional[Path] = RigOpt, src: Optional[Path] = FromOpt, twin: bool = TwinOpt,
            seed: int = SeedOpt, board: Optional[Path] = BoardOpt,
            restart: bool = typer.Option(False, "--restart", help="Forget earlier progress in WORK."),
            store: Optional[Path] = StoreOpt) -> None:
    """The guided sequence intrinsics -> extrinsics -> verify -> targets; resumes where it stopped."""
    _run_steps(("intrinsics", "extrinsics", "verify", "targets"), work=work, rig_path=rig, src=src, twin=twin,
               seed=seed, board=board, redo=restart, store=store)


@app.command("gaze")
def gaze_cmd(child: str = typer.Option(..., "--child", help="The child's pseudonymous code."),
             src: Optional[Path] = FromOpt, twin: bool = TwinOpt, seed: int = SeedOpt, rig: Optional[Path] = RigOpt,
             store: Optional[Path] = StoreOpt,
             not_fixating: bool = typer.Option(False, "--twin-not-fixating", hidden=True)) -> None:
    """Per-child gaze calibration: 9 targets, fixation >= 0.5 s, Eq. (2) fit, compared with the last fit."""
    try:
        r = _rig(rig)
        if twin:  # a known twin child (Eq. (2) inverted) looks at the 9 targets
            src = (src or Path("calibration_work")) / "twin_gaze"
            rng = np.random.default_rng(seed)
            for tid, pos in default_gaze_targets(r).items():
                save_gaze_recording(src, simulate_recording(tid, pos, params=GazeModelParams(2.2, 0.05, 2.9, -0.02),
                                                            eye_mm=r.child_eye_mm, rng=rng, outlier_frac=0.1,
                                                            fixates=not not_fixating))
        if src is None:
            raise CalibrationError("no gaze recordings", todo="pass --from DIR (with gaze/*.npz) or --twin")
        result = calibrate_gaze(load_gaze_recordings(src), child=child)
    except CalibrationError as exc:
        _fail(exc)
    p = result.params
    console.print(f"child {child}: a0={p.a0:.3f} a1={p.a1:.4f} b0={p.b0:.3f} b1={p.b1:.4f}, residual "
                  f"{result.residual_deg:.2f} deg, fixated {len(result.fixated)} targets, missed {result.missed or 'none'}")
    if store is not None:
        try:
            db = _open_store(store)
        except CalibrationError as exc:
            _fail(exc)
        try:
            prev = db.get_child_param(child, "gaze_model")
            if prev:
                d = compare_fits(GazeModelParams.from_dict(json.loads(prev)), p)
                console.print(f"previous fit differs by {d:.2f} deg on average")
            db.set_child_param(child, "gaze_model", json.dumps({**p.to_dict(), "date": _dt.date.today().isoformat()}))
            from gazetable.service.store.audit import local_who
            db.add_audit(who=local_who(), action="calibrated", child_code=child,
                         detail=f"gaze model, residual {result.residual_deg:.2f} deg")
            db.flush()
        finally:
            db.close()
        console.print(f"stored for child {child} in {store}")


@app.command("capture")
def capture_cmd(config: Optional[Path] = typer.Option(None, "--config", help="Service config naming the devices."),
                out: Path = typer.Option(Path("calibration_images"), "--out", help="Folder for the captured views."),
                board: Optional[Path] = BoardOpt,
                views: str = typer.Option("plan", "--views", help="'plan' (the guided default plan) or view ids, "
                                                                  "comma-separated (table, seat_00, robot, ...)."),
                settle_s: float = typer.Option(1.0, "--settle-s", help="Frames read per view before keeping the last."),
                still_scale: float = typer.Option(STILL_SCALE, "--still-scale",
                                                  help="Depth units' colour stills over the stream size (1: stream)."),
                yes: bool = typer.Option(False, "--yes", help="Do not wait for Enter between views.")) -> None:
    """Capture board views live from the configured devices into OUT (then run the steps --from OUT).

    For each placement the wizard says where to hold the board, waits for Enter, keeps each
    sensor's newest frame, and reports the corners found and which sensors are still unlinked.
    The depth units' colour comes as a still at ``--still-scale`` x the stream (depth at the stream size).
    """
    from gazetable.cli.compose import build_devices
    from gazetable.drivers.base import DeviceError
    from gazetable.service.config import ConfigError, load_config

    try:
        spec = _board(board)
        cfg = load_config(config)
        rig = cfg.load_rig()
        devices = build_devices(cfg, rig=rig)
    except (CalibrationError, ConfigError, RigError) as exc:
        _fail(exc)
    plan = {p.view_id: p.instruction for p in capture_plan(spec, child_eye_mm=rig.child_eye_mm, aim=aim_from_rig(rig))}
    plan.update(TARGET_INSTRUCTIONS)
    wanted = list(plan) if views == "plan" else [v.strip() for v in views.split(",") if v.strip()]
    det = BoardDetector(spec)
    found = []
    opened = []
    stills = StillGrabber(rig, scale=still_scale)
    try:
        if still_scale != 1.0:
            stills.prepare(devices)
        for d in devices:
            d.open()
            opened.append(d)
        for k, vid in enumerate(wanted):
            console.rule(f"view {k + 1}/{len(wanted)}: {vid}")
            console.print(plan.get(vid, "hold the board where the sensors you want to link can see it"))
            if not yes:
                typer.prompt("press Enter to capture", default="", show_default=False)
            for sid, (image, depth) in sorted(capture_view(opened, settle_s=settle_s,
                                                           stills=stills if still_scale != 1.0 else None).items()):
                v = det.detect(image, sensor_id=sid, view_id=vid)
                save_view_images(out, sid, vid, image, depth)
                if v is None:
                    console.print(f"  {sid}: [yellow]no board[/]")
                else:
                    found.append(v)
                    console.print(f"  {sid}: [green]{v.n} corners[/] (sharpness {v.sharpness:.0f})")
            conn = connectivity(found, sorted(rig.sensors))
            if conn.unconnected:
                console.print(f"  [dim]still unlinked: {', '.join(conn.unconnected)}[/]")
    except DeviceError as exc:
        _fail(exc)
    finally:
        stills.close()
        for d in opened:
            d.close()
    console.print(f"{len(found)} detections saved under [bold]{out}[/]; next: gazetable calibrate run --from {out}")


from gazetable.cli import calibrate_sync  # noqa: E402  (its `sync` command joins this group)

calibrate_sync.register(app)
