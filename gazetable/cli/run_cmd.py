"""``gazetable run`` (the service) and ``gazetable demo`` (the twin, or a replay, plus the dashboard)."""

from __future__ import annotations

import contextlib
import importlib
import importlib.util
import logging
from pathlib import Path
from collections.abc import Callable
from typing import Any, Optional

import typer

from gazetable.cli import clinic_wiring
from gazetable.cli.compose import (WiringError, analysis_stages, build_devices, device_serials, eventbox_url,
                                   make_daemon, replay_config, twin_available)
from gazetable.cli.gaze_replay import gaze_session_config, gaze_session_paths, gaze_session_stages
from gazetable.cli.session_hooks import correction_hook, session_summaries, stop_hook
from gazetable.core.rig import Rig, RigError
from gazetable.drivers.base import Device
from gazetable.service.config import Config, ConfigError, load_config
from gazetable.service.daemon import Daemon
from gazetable.service.exit_guard import ExitGuard, process_guard
from gazetable.service.pipeline_spec import ANALYSIS, StageSpec
from gazetable.service.store import Store, StoreError, open_store

logger = logging.getLogger(__name__)

WEB_MODULE = "gazetable.cli.web_cmd"


def _setup_logging(level: str) -> None:
    from gazetable.cli.main import setup_logging  # late: main imports this module while registering

    setup_logging(level)


class WebHandle:
    """The running web side: its URL and how to stop it."""

    def __init__(self, url: str, stop: Callable[[], None]) -> None:
        self.url = url
        self.stop = stop


def _web_module() -> Any:
    """``gazetable.cli.web_cmd`` when the web part is installed (else ``None``)."""
    if importlib.util.find_spec(WEB_MODULE) is None:
        return None
    web = importlib.import_module(WEB_MODULE)
    return web if hasattr(web, "start_web") else None


def dashboard_sinks(config: Config, *, store: Store, rig: Rig) -> tuple[Any, list[StageSpec]]:
    """The dashboard (viser on loopback) and its pipeline sink, or ``(None, [])`` without the web part."""
    web = _web_module()
    if web is None or not hasattr(web, "make_dashboard"):
        return None, []
    from gazetable.web.dashboard.live import DashboardStage

    dashboard = web.make_dashboard(config, store, rig)
    reads = ("faces", "selected_sensor", "selection_reason", "gaze", "objects", "attention", "episodes")
    return dashboard, [StageSpec(DashboardStage(dashboard), ANALYSIS, may_read=reads)]


def start_web(config: Config, *, store: Store, daemon: Daemon, dashboard: Any = None,
              inbox: Any = None, summaries: Any = None, box: Any = None, box_url: str = "", clinic: Any = None,
              follow: Callable[[str | None], None] | None = None) -> WebHandle | None:
    """The web hook: FastAPI (and the proxied dashboard) via ``gazetable.cli.web_cmd.start_web``.

    Without a dashboard the API's live state comes from :meth:`Daemon.status`. Returns ``None``
    (and serves nothing) when the web part is not installed. A session stopped from the web
    gets its summary written by ``summaries``; corrections reach the child's prior. ``GET /doctor``
    reports on the daemon (its :class:`DoctorStage`, when the pipeline has one) and ``box`` (the
    running event box at ``box_url``). With a clinic store the clinic's pages are served too, and
    ``follow(code)`` runs before a session starts (the child's calibration and prior).
    """
    web = _web_module()
    if web is None:
        return None
    from gazetable.service.doctor.live import DoctorStage, live_report
    from gazetable.web.models import Controls

    stage = next((s for s in daemon.pipeline.stages if isinstance(s, DoctorStage)), None)
    serials = device_serials(config)

    def on_start(sid: int, code: str | None, _video: bool) -> None:
        if follow is not None:
            follow(code)
        daemon.attach_session(sid, code)

    controls = Controls(on_session_start=on_start,
                        on_session_stop=stop_hook(daemon, summaries),
                        on_marker=inbox.put_marker if inbox is not None else None,
                        on_object_label=_label_hook(daemon),
                        on_correction=correction_hook(daemon, store, summaries),
                        doctor_report=lambda: live_report(config, daemon=daemon, stage=stage, serials=serials, box=box,
                                                          box_url=box_url).to_dict())
    if dashboard is not None:  # the dashboard's own panels use the same hooks
        dashboard.controls = _merge_controls(dashboard.controls, controls)
    url, stop = web.start_web(config, store, dashboard if dashboard is not None else daemon.status, daemon.rig,
                              controls=controls, clinic=clinic)
    return WebHandle(url, stop)


def _label_hook(daemon: Daemon) -> Callable[[str, str], None] | None:
    """Therapist labels reach every stage that names objects (the objects stage's tracker, or the
    twin's observation stage), which keep them across frames; the next FrameSet carries them."""
    setters = [s.set_label for s in daemon.pipeline.stages if callable(getattr(s, "set_label", None))]
    if not setters:
        return None

    def set_label(object_id: str, label: str) -> None:
        for setter in setters:
            setter(object_id, label)
        logger.info("object %s labelled %r", object_id, label)
    return set_label


def _merge_controls(first: Any, second: Any) -> Any:
    """Hooks of ``second`` where ``first`` has none, and both where both have one."""
    import dataclasses

    def both(a: Any, b: Any) -> Any:
        if a is None or b is None:
            return a or b
        return lambda *args: (a(*args), b(*args))
    if first is None:
        return second
    return dataclasses.replace(first, **{f.name: both(getattr(first, f.name), getattr(second, f.name))
                                         for f in dataclasses.fields(second)})


def open_bus(config: Config, *, store: Store, session_id: Callable[[], int | None], inbox: Any = None,
             cue_sinks: list[Callable[[Any], None]] | None = None, robot_pose: Any = None) -> Any:
    """The table's Zenoh session (explicit endpoints, no multicast).

    Cues and markers that arrive go to the store (in the running session) and, when ``inbox``
    is given, to the episode stage (joint attention, trial structure). Cues also go to every
    callable in ``cue_sinks`` (filled later: the twin devices' ``handle_cue``, so the scripted
    child reacts to the robot's live cues). The robot's head poses go to ``robot_pose`` (the
    attention stage's ``RobotPoseInput``).
    """
    from gazetable.service.bus import TableBus, bus_config_from

    bus_cfg = bus_config_from(config.table_id, config.zenoh)

    def keep(add: Callable[[int, Any], bool], put: Callable[[Any], None] | None) -> Callable[[Any], None]:
        def on(msg: Any) -> None:
            if put is not None:
                put(msg)
            sid = session_id()
            if sid is not None:
                add(sid, msg)
        return on
    def on_cue(cue: Any) -> None:
        if inbox is not None:
            inbox.put_cue(cue)
        for sink in list(cue_sinks or ()):
            try:
                sink(cue)
            except Exception:  # noqa: BLE001 - a device's cue hook must not break the bus callback
                logger.exception("cue sink failed for cue %s", getattr(cue, "cue_id", "?"))
    return TableBus(bus_cfg, on_cue=keep(store.add_cue, on_cue),
                    on_marker=keep(store.add_marker, inbox.put_marker if inbox is not None else None),
                    on_robot_pose=robot_pose.put if robot_pose is not None else None).open()


def open_eventbox(config: Config, *, store: Store, daemon: Daemon, url: str, inbox: Any = None,
                  sender: Any = None) -> Any:
    """The serial event box at ``url``: its markers go to the store (running session), the episode
    stage and the bus (through the bus stage's ``sender``)."""
    from gazetable.drivers.eventbox import EventBox

    assert config.eventbox is not None

    def on_marker(marker: Any) -> None:
        if daemon.session_id is not None:
            store.add_marker(daemon.session_id, marker)
        if inbox is not None:
            inbox.put_marker(marker)
        if sender is not None:
            sender.marker(marker)
    return EventBox(url, on_marker=on_marker, baudrate=config.eventbox.baudrate).start()


def observation_stages(config: Config, *, rig: Rig, store: Store, inbox: Any, noise_scale: float,
                       robot_pose: Any = None) -> tuple[list[Any], list[StageSpec]]:
    """Twin devices wrapped in truth taps and the stages with perception bypassed (see twin_gaze)."""
    from gazetable.cli.twin_gaze import TruthTap, TwinGazeStage
    from gazetable.drivers.twin.device import TwinDevice
    from gazetable.service.attention import AttentionStage, EpisodeStage
    from gazetable.service.attention.prior import PriorBook
    from gazetable.service.attention.saliency_stage import SaliencyStage
    from gazetable.service.pipeline_spec import observation_stages as spec_of

    devices = [TruthTap(d) if isinstance(d, TwinDevice) else d for d in build_devices(config, rig=rig)]
    taps = [d for d in devices if isinstance(d, TruthTap)]
    priors = PriorBook(store)
    return devices, spec_of(gaze_source=TwinGazeStage(taps, rig=rig, noise_scale=noise_scale), saliency=SaliencyStage(),
                            attention=AttentionStage(priors=priors, robot_pose=robot_pose),
                            episodes=EpisodeStage(inbox=inbox, priors=priors))


def _log_robot_poses(poses: Any) -> None:
    """At stop: what arrived on ``robot/pose`` (taken, malformed, stale) and how often it was used."""
    s = poses.stats()
    if s["ok"] or s["malformed"] or s["stale"]:
        logger.info("robot poses: %d taken, %d malformed, %d stale; %d FrameSets used a pose, %d the rig's "
                    "point after poses stopped", s["ok"], s["malformed"], s["stale"], s["frames_posed"],
                    s["frames_fallback"])


def serve(config: Config, *, duration_s: float | None = None, with_web: bool = False,
          with_bus: bool = False, with_analysis: bool = True, gaze: str = "perception",
          gaze_noise: float = 1.0, guard: ExitGuard | None = None,
          wrap_device: Callable[[Device], Device] | None = None) -> int:
    """Build the daemon from ``config`` (with the bus and web sides) and run it until a signal or ``duration_s``.

    ``gaze="observation"`` bypasses perception on a twin device (gaze from the twin's true eyes
    with ``gaze_noise`` x the seed-002 error; see :mod:`gazetable.cli.twin_gaze`). Cues from the
    bus reach every twin device (``handle_cue``). Resources are opened in dependency order
    (store, bus, dashboard, daemon, web) and released in reverse; a failure while building is
    one line naming what failed, exit code 2. With ``guard`` (the console entry point's,
    :func:`process_guard`), the process is gone within its deadline of the stop request. A replay
    of a gaze session (a DREAM import) runs its rays through attention and episodes
    (:mod:`gazetable.cli.gaze_replay`). Each session that ends gets its summary written.
    ``wrap_device`` wraps every device (fault injection in tests: ``drivers/fault.py``).
    """
    code = _serve(config, guard, duration_s=duration_s, with_web=with_web, with_bus=with_bus,
                  with_analysis=with_analysis, gaze=gaze, gaze_noise=gaze_noise, wrap_device=wrap_device)
    if guard is not None:
        guard.finished(code)
    return code


def _serve(config: Config, guard: ExitGuard | None, *, duration_s: float | None, with_web: bool, with_bus: bool,
           with_analysis: bool, gaze: str, gaze_noise: float,
           wrap_device: Callable[[Device], Device] | None) -> int:
    def during(name: str, fn: Callable[[], object]) -> Callable[[], object]:
        return guard.during(name, fn) if guard is not None else fn

    with contextlib.ExitStack() as stack:
        try:
            rig = config.load_rig()
            store = open_store(config.data_dir)
            stack.callback(during("store close", store.close))
            clinic = None
            if config.clinic is not None:
                clinic, replicator = clinic_wiring.start_replication(config, store)
                # Stopped after the summaries close: its last sync sends a summary written at the stop.
                stack.callback(during("clinic replication stop", replicator.stop))
            summaries = session_summaries(store)
            if summaries is not None:
                stack.callback(during("session summaries", summaries.close))  # before the store closes
                summaries.catch_up()  # sessions that ended without one: a crash, a stop by signal
            sinks: list[StageSpec] = []
            before: list[StageSpec] = []
            inbox = None
            robot_pose = None
            devices = None
            if gaze not in ("perception", "observation"):
                raise ValueError(f"--gaze: {gaze!r} is not perception or observation")
            gaze_session = bool(gaze_session_paths(config))
            if gaze_session and not with_analysis:
                raise ValueError("--no-analysis: a gaze session (DREAM import) has only gaze, which analysis reads")
            if gaze_session:
                config = gaze_session_config(config, rig=rig)
            if with_analysis:
                from gazetable.service.attention import EventInbox
                from gazetable.service.attention.robot_pose import RobotPoseInput

                inbox = EventInbox()
                robot_pose = RobotPoseInput.from_rig(rig)
                stack.callback(_log_robot_poses, robot_pose)
                if gaze_session:
                    devices, before = gaze_session_stages(config, rig=rig, store=store, inbox=inbox)
                elif gaze == "observation":
                    devices, before = observation_stages(config, rig=rig, store=store, inbox=inbox,
                                                         noise_scale=gaze_noise, robot_pose=robot_pose)
                else:
                    before = analysis_stages(config, rig=rig, store=store, inbox=inbox, robot_pose=robot_pose)
            if wrap_device is not None:
                devices = [wrap_device(d) for d in (devices if devices is not None else build_devices(config, rig=rig))]
            holder: dict[str, Daemon] = {}
            cue_sinks: list[Callable[[Any], None]] = []
            if with_bus:
                from gazetable.service.bus import BusStage
                from gazetable.service.pipeline_spec import bus_stage

                bus = open_bus(config, store=store, inbox=inbox, cue_sinks=cue_sinks, robot_pose=robot_pose,
                               session_id=lambda: holder["d"].session_id if "d" in holder else None)
                stack.callback(during("bus close", bus.close))
                bus_sink = BusStage(bus)
                sinks.append(bus_stage(bus_sink))
                watch = clinic_wiring.watch_clinic_link(config, bus)
                if watch is not None:
                    stack.callback(during("clinic link watch stop", watch.stop))
            dashboard = None
            web_stops_dashboard = False
            if with_web:
                dashboard, dash_sinks = dashboard_sinks(config, store=store, rig=rig)
                # Until the web handle owns it (its stop() also stops the dashboard), stop it here.
                stack.callback(during("dashboard stop", lambda: None if web_stops_dashboard or dashboard is None
                                         else dashboard.stop()))
                sinks += dash_sinks
            if with_web:  # GET /doctor's view of the frames (one per sensor and second)
                from gazetable.service.doctor.live import DoctorStage

                sinks.append(StageSpec(DoctorStage(rig), ANALYSIS, may_read=("faces", "camera_run")))
            daemon = make_daemon(config, devices=devices, store=store, before=before, sinks=sinks, close_store=False)
            holder["d"] = daemon
            follow = clinic_wiring.child_follower(config, store=store, clinic=clinic, stages=daemon.pipeline.stages)
            if follow is not None:
                follow(config.session.child_code)
            # The composition root hands each live cue to the twin (a replay cannot react).
            cue_sinks += [d.handle_cue for d in daemon.devices if callable(getattr(d, "handle_cue", None))]
            box, box_url = None, ""
            if config.eventbox is not None:
                box_url = eventbox_url(config, daemon.devices, stack)
                box = open_eventbox(config, store=store, daemon=daemon, inbox=inbox, url=box_url,
                                    sender=bus_sink.sender if with_bus else None)
                stack.callback(during("event box stop", box.stop))
            if with_web:
                handle = start_web(config, store=store, daemon=daemon, dashboard=dashboard, inbox=inbox,
                                   summaries=summaries, box=box, box_url=box_url, clinic=clinic, follow=follow)
                if handle is not None:
                    web_stops_dashboard = True
                    stack.callback(during("web stop", handle.stop))
        except (StoreError, RigError, WiringError, ValueError, OSError, RuntimeError) as exc:
            typer.echo(f"gazetable: {exc}", err=True)
            return 2
        except Exception as exc:  # noqa: BLE001 - e.g. zenoh cannot listen: one line, not a traceback
            typer.echo(f"gazetable: cannot start: {type(exc).__name__}: {exc}", err=True)
            return 2
        if guard is not None:
            guard.step("daemon stop")  # run() stops it (capture, stages, session end) first
            guard.watch(daemon.wait)
        code = daemon.run(duration_s=duration_s)
        if summaries is not None and daemon.session_id is not None:
            if daemon.stop_reason.startswith("signal "):  # asked to go (systemd waits): the next start writes it
                logger.info("session %d summary: written at the next start", daemon.session_id)
            else:  # it ended by itself (a replay's end, --seconds): written before the store closes
                summaries.request(daemon.session_id)
        return code


def _load(config_file: Optional[Path]) -> Config:
    try:
        return load_config(config_file)
    except ConfigError as exc:
        typer.echo(f"gazetable: {exc}", err=True)
        raise typer.Exit(2) from None


def register(app: typer.Typer) -> None:
    @app.command("run")
    def run(config_file: Optional[Path] = typer.Option(None, "--config", "-c", help="Config TOML (default: twin)."),
            seconds: Optional[float] = typer.Option(None, "--seconds", help="Stop after this long (default: run until SIGTERM)."),
            no_analysis: bool = typer.Option(False, "--no-analysis", help="Capture and store only (no perception/attention)."),
            gaze: str = typer.Option("perception", "--gaze",
                                     help="perception, or observation: on a twin device, gaze from the twin's true "
                                          "eyes plus the seed-002 error (no face/gaze perception; for live-cue tests)."),
            gaze_noise: float = typer.Option(1.0, "--gaze-noise", help="With --gaze observation: x the seed-002 gaze error (0 = exact)."),
            no_web: bool = typer.Option(False, "--no-web", help="No web server or dashboard (bus and store only)."),
            log_level: str = typer.Option("INFO", "--log-level", help="DEBUG, INFO, WARNING or ERROR.")) -> None:
        """Run the service: devices, capture, synchronizer, stages, store (and the web server)."""
        _setup_logging(log_level)
        raise typer.Exit(serve(_load(config_file), duration_s=seconds, with_web=not no_web, with_bus=True,
                              with_analysis=not no_analysis, gaze=gaze, gaze_noise=gaze_noise,
                              guard=process_guard()))

    @app.command("demo")
    def demo(replay: Optional[Path] = typer.Option(None, "--replay", help="Replay this session folder instead of the twin."),
             live: bool = typer.Option(False, "--live", help="Render the twin live instead of looping a pre-rendered session."),
             scenario: str = typer.Option("demo", "--scenario", help="Twin scenario to pre-render and loop."),
             seed: int = typer.Option(0, "--seed", help="Twin seed."),
             config_file: Optional[Path] = typer.Option(None, "--config", "-c", help="Config TOML (data dir, web, zenoh)."),
             seconds: Optional[float] = typer.Option(None, "--seconds", help="Stop after this long."),
             no_analysis: bool = typer.Option(False, "--no-analysis", help="Capture and store only."),
             log_level: str = typer.Option("INFO", "--log-level")) -> None:
        """Run on the synthetic twin table with the dashboard.

        By default the twin scenario is pre-rendered once into the data directory (cached) and
        looped at its recorded 30 fps: two cores cannot render five sensors live beside the pipeline.
        """
        _setup_logging(log_level)
        cfg = _load(config_file)
        if replay is None and not live:
            if not twin_available():
                typer.echo("gazetable demo: the twin is not installed in this build; "
                           "run `gazetable demo --replay SESSION_DIR` with a recorded session", err=True)
                raise typer.Exit(2)
            replay = _cached_twin(cfg, scenario=scenario, seed=seed)
        if replay is not None:
            cfg = replay_config(cfg, replay, loop=True)
        raise typer.Exit(serve(cfg, duration_s=seconds, with_web=True, with_bus=True, with_analysis=not no_analysis,
                               guard=process_guard()))


def _cached_twin(cfg: Config, *, scenario: str, seed: int) -> Path:
    """The pre-rendered twin session for the demo (rendered on first use, with a progress report)."""
    from gazetable.core.progress import Progress
    from gazetable.drivers.twin.scenario import ScenarioError
    from gazetable.drivers.twin.session import cached_session

    rig = cfg.load_rig()
    with Progress(f"pre-rendering twin scenario {scenario} (once; cached)", log=logger) as bar:
        try:
            return cached_session(scenario, rig=rig, seed=seed, cache_dir=cfg.data_dir / "twin_cache",
                                  progress=bar.update)
        except (ScenarioError, ValueError, OSError) as exc:
            typer.echo(f"gazetable demo: cannot pre-render the twin: {exc}", err=True)
            raise typer.Exit(2) from None
