"""Wiring for the daemon commands: config -> devices, stages, store, Daemon.

This is the composition root's one place that knows which driver class serves which device
kind (the twin included, which only ``gazetable.cli`` may import) and which stages it builds;
where each runs and what it reads and writes is their spec (service/pipeline_spec.py). Drivers
still being written elsewhere are imported lazily, so a missing one is a clear message naming
the device rather than an import error at start-up.
"""

from __future__ import annotations

import contextlib
import ctypes
import importlib
import importlib.util
import logging
import shutil
import signal
import subprocess
import sys
import tempfile
import time
from collections.abc import Callable, Mapping, Sequence
from pathlib import Path
from typing import Any

from gazetable.core.rig import Rig
from gazetable.drivers.base import Device
from gazetable.drivers.pace import ConsumerPace
from gazetable.drivers.replay import ReplayDevice
from gazetable.drivers.session_format import SessionFormatError, read_manifest
from gazetable.service.config import TWIN_EVENTBOX, Config, DeviceConfig
from gazetable.service.daemon import Daemon
from gazetable.service.pipeline import StoreStage
from gazetable.service.pipeline_spec import PipelineSpec, StageSpec, store_stage, table_stages
from gazetable.service.stage import FrameContext
from gazetable.service.store import Store, open_store

logger = logging.getLogger(__name__)

TWIN_MODULE = "gazetable.drivers.twin.device"
DEFAULT_SCENARIO = "demo"
PACE_LEAD_PERIODS = 3.5


class WiringError(RuntimeError):
    """A device or stage that cannot be built from the config; the message names it."""


def twin_available() -> bool:
    """Whether the synthetic twin device exists in this install."""
    try:
        return importlib.util.find_spec(TWIN_MODULE) is not None
    except ModuleNotFoundError:
        return False


def _driver(module: str, cls: str, what: str) -> Any:
    try:
        return getattr(importlib.import_module(module), cls)
    except ModuleNotFoundError as exc:
        if exc.name and module.startswith(exc.name):
            raise WiringError(f"{what}: driver {module}.{cls} is not installed in this build") from None
        raise


def build_device(dev: DeviceConfig, *, name: str, rig: Rig, twin_skip_late: bool = True) -> Device:
    """One device from its config entry (``name`` is its id in logs and health).

    ``twin_skip_late=False``: a live twin renders every instant in order, late, instead of
    skipping to the present (the sync measurement needs every frame at the scenario's rate).
    """
    what = f"devices[{name}] ({dev.kind})"
    if dev.kind == "replay":
        assert dev.file is not None  # the config model requires it
        sensors = [s.sensor_id for s in dev.streams] or None
        # At sensor rate MJPG frames stay encoded until a stage looks at them (core/encoded.py); a
        # replay without real-time pacing (offline re-analysis) decodes in its capture threads, on
        # the spare core; a daemon paces it by its pipeline (make_daemon), a recorder by its writes
        return ReplayDevice(dev.file, realtime=dev.realtime, loop=bool(dev.loop), sensors=sensors, device_id=name,
                            encoded=dev.realtime)
    if dev.kind == "twin":
        twin = _driver(TWIN_MODULE, "TwinDevice", what)
        return twin(dev.scenario or DEFAULT_SCENARIO, rig=rig, seed=dev.seed, realtime=dev.realtime,
                    loop=dev.loop is not False, sensor_ids=[s.sensor_id for s in dev.streams] or None,
                    device_id=name, skip_late=twin_skip_late)
    s = dev.streams[0]  # webcams and OAKs have exactly one stream (the config model checks it)
    if dev.kind == "webcam":
        cls = _driver("gazetable.drivers.webcam", "WebcamDevice", what)
        assert dev.path is not None
        source: int | str = int(dev.path) if dev.path.isdigit() else dev.path
        return cls(source, sensor_id=s.sensor_id, role=s.role, width=s.width, height=s.height, fps=s.fps,
                   device_id=name, encoded=True)
    cls = _driver("gazetable.drivers.oak", "OakDevice", what)
    return cls(dev.mxid, sensor_id=s.sensor_id, role=s.role, width=s.width, height=s.height, fps=s.fps,
               device_id=name)


def _pace_lead_ns(session: Path) -> int:
    """How far a paced replay may run ahead of the last finished FrameSet: 3.5 periods, so at most
    three FrameSets are in flight (what the perception thread's backlog and the hand-off hold
    without superseding one), and the data still decide a tick whose reference frame is missing."""
    try:
        fps = max((s.info.fps for s in read_manifest(session).streams), default=30.0)
    except SessionFormatError:
        fps = 30.0  # the capture thread reports the damaged session when it opens it
    return int(PACE_LEAD_PERIODS * 1e9 / fps)


def build_devices(config: Config, *, rig: Rig, twin_skip_late: bool = True) -> list[Device]:
    return [build_device(d, name=config.device_name(i), rig=rig, twin_skip_late=twin_skip_late)
            for i, d in enumerate(config.devices)]


def device_serials(config: Config) -> dict[str, str]:
    """Sensor id -> the serial of the configured device it comes from (webcams by udev, OAKs by MXID)."""
    from gazetable.drivers.discovery.udev import serial_for_path

    out = {}
    for dev in config.devices:
        serial = ""
        if dev.kind == "oak":
            serial = dev.mxid or ""
        elif dev.kind == "webcam" and dev.path:
            serial = serial_for_path(dev.path)
        if serial:
            out.update({s.sensor_id: serial for s in dev.streams})
    return out


def _die_with_parent() -> None:
    """In a child before exec: SIGTERM it when this process dies, however (Linux prctl)."""
    ctypes.CDLL(None, use_errno=True).prctl(1, signal.SIGTERM)  # PR_SET_PDEATHSIG


def eventbox_url(config: Config, devices: Sequence[Device], stack: contextlib.ExitStack) -> str:
    """The serial URL of the configured event box; for ``twin``, the host end of a socat pty pair
    whose other end the twin's emulated box (a process of its own) serves, lighting the twin
    devices' LED (stopped with ``stack``)."""
    assert config.eventbox is not None
    if config.eventbox.url != TWIN_EVENTBOX:
        return config.eventbox.url
    board_cls = _driver("gazetable.drivers.twin.eventbox", "FlashBoard", "eventbox (twin)")
    twin_cls = _driver(TWIN_MODULE, "TwinDevice", "eventbox (twin)")
    twins = [d for d in (getattr(d, "twin", d) for d in devices) if isinstance(d, twin_cls)]
    socat = shutil.which("socat")
    if not twins or socat is None:
        raise WiringError("eventbox.url = 'twin' needs a twin device and socat (deploy/apt-packages.txt)")
    folder = Path(tempfile.mkdtemp(prefix="gazetable-eventbox-"))
    stack.callback(shutil.rmtree, folder, ignore_errors=True)
    host, box = folder / "host", folder / "box"
    procs = [subprocess.Popen([socat, f"pty,raw,echo=0,link={host}", f"pty,raw,echo=0,link={box}"],
                              stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, preexec_fn=_die_with_parent)]
    stack.callback(lambda: [(p.terminate(), p.wait(5)) for p in reversed(procs)])
    deadline = time.monotonic() + 5.0
    while not (host.exists() and box.exists()):
        if procs[0].poll() is not None or time.monotonic() > deadline:
            raise WiringError("eventbox (twin): socat did not create its pty pair")
        time.sleep(0.01)
    board = board_cls(folder / "flashes", create=True)
    stack.callback(board.close)
    for twin in twins:
        twin.follow_flashes(board)
    seed = next((d.seed for d in config.devices if d.kind == "twin"), 0)
    procs.append(subprocess.Popen([sys.executable, "-m", "gazetable.drivers.twin.eventbox", "--port", str(box),
                                   "--board", str(board.path), "--seed", str(seed)], stdout=subprocess.PIPE, text=True,
                                  preexec_fn=_die_with_parent))
    ready = procs[-1].stdout.readline() if procs[-1].stdout is not None else ""  # its imports take a moment
    if ready.strip() != "twin event box ready":
        raise WiringError(f"eventbox (twin): the emulated box did not start (exit {procs[-1].poll()})")
    return str(host)


def sensor_ids_for(config: Config, devices: Sequence[Device], rig: Rig) -> list[str]:
    """The sensors FrameSets cover: configured streams, recorded streams of replays, else the rig's."""
    ids = config.sensor_ids()
    for dev_cfg, dev in zip(config.devices, devices):
        if not dev_cfg.streams:
            if isinstance(dev, ReplayDevice):
                ids += [s.info.sensor_id for s in dev.manifest.streams]
            else:
                ids += [s for s in rig.sensors if s not in ids]
    return list(dict.fromkeys(ids))


def analysis_stages(config: Config, *, rig: Rig, store: Store | None, inbox: Any = None, robot_pose: Any = None,
                    child_params: Mapping[str, Any] | None = None) -> list[StageSpec]:
    """Perception and attention, declared as the table's spec says (pipeline_spec.table_stages).
    Per-child object priors come from the store; cues and markers reach the episode stage through
    ``inbox`` (an ``EventInbox``, shared with the bus); the robot's head poses reach attention
    through ``robot_pose`` (a ``RobotPoseInput``, fed by the bus). ``child_params``: per-child gaze
    model parameters (``GazeModelParams`` by child code) the gaze stage uses for those children
    (and the posterior expects their calibrated gaze error).
    """
    try:
        from gazetable.core.models import model_path, verify_model
        from gazetable.service.attention import AttentionStage, EpisodeStage, EventInbox, MapStage, ObjectsStage
        from gazetable.service.attention.gaze_error import ErrorModels
        from gazetable.service.attention.prior import PriorBook
        from gazetable.service.attention.prepared import MapLabelsStage
        from gazetable.service.attention.saccades import SaccadeGate
        from gazetable.service.attention.saliency_stage import SaliencyStage
        from gazetable.service.perception import build_perception_stages
    except ImportError as exc:
        raise WiringError(f"perception/attention stages are not installed in this build ({exc})") from None
    path = model_path(data_dir=config.data_dir)
    verify_model(path)  # ModelError: names the file, the expected hash and `gazetable models fetch`
    # the selector's periodic checks of the other cameras run beside the perception thread
    face, selector, gaze = build_perception_stages(rig, model_path=path, background_checks=True,
                                                   child_params=child_params)
    priors = PriorBook(store)
    table = [s.sensor_id for s in rig.by_role("table_depth")]
    table_id = table[0] if table else None
    attention = AttentionStage(priors=priors, robot_pose=robot_pose, saccades=SaccadeGate(),
                               error_models=ErrorModels(c for c, p in (child_params or {}).items() if p.calibrated))
    return table_stages(face=face, selector=selector, gaze=gaze, objects=ObjectsStage(sensor_id=table_id),
                        map_=MapStage(), saliency=SaliencyStage(sensor_id=table_id),
                        map_labels=MapLabelsStage(), attention=attention,
                        episodes=EpisodeStage(inbox=inbox or EventInbox(), priors=priors))


def pipeline_for(*, store: Store | None, before: Sequence[StageSpec] = (), sinks: Sequence[StageSpec] = (),
                 **options: Any) -> PipelineSpec:
    """The daemon's spec: ``before`` (perception, attention), the store, then ``sinks``; ``options``
    are :class:`PipelineSpec`'s thread options (its defaults are the product's)."""
    stored = [store_stage(StoreStage(store))] if store is not None else []
    return PipelineSpec((*before, *stored, *sinks), **options)


def make_daemon(config: Config, *, devices: Sequence[Device] | None = None, store: Store | None = None,
                before: Sequence[StageSpec] = (), sinks: Sequence[StageSpec] = (), close_store: bool = True,
                spec: PipelineSpec | None = None, open_db: bool = True) -> Daemon:
    """A daemon wired from ``config``: its rig, devices, the data directory's store (none with
    ``open_db=False``) and the pipeline ``spec`` (default: :func:`pipeline_for` of the store,
    ``before`` and ``sinks``)."""
    if spec is not None and (before or sinks):
        raise ValueError("make_daemon: give the stages either as a spec or as before/sinks, not both")
    rig = config.load_rig()
    owns_store = store is None and open_db
    if owns_store:
        store = open_store(config.data_dir)
    try:
        devs = list(devices) if devices is not None else build_devices(config, rig=rig)
        ids = sensor_ids_for(config, devs, rig)
        spec = spec if spec is not None else pipeline_for(store=store, before=before, sinks=sinks)
        for d in devs:  # a replay without real-time pacing runs as fast as this pipeline takes it
            if isinstance(d, ReplayDevice) and not d.realtime and d.pace is None:
                d.pace = ConsumerPace(lead_ns=_pace_lead_ns(d.path))
        paces = [d.pace for d in devs if isinstance(d, ReplayDevice) and d.pace is not None]
        daemon = Daemon(config, devices=devs, spec=spec, store=store, rig=rig, sensor_ids=ids,
                        close_store=close_store, on_frameset=_report_to(paces) if paces else None)
        if paces:  # the replay waits for the pipeline: its pauses are no stall, its stamps lag the host clock
            daemon.synchronizer.host_clock = False
        # the rig's measured sensor latencies (gazetable calibrate sync) correct every frame stamp
        daemon.synchronizer.set_offsets({k: v for k, v in rig.latency_offsets_ns().items() if k in ids})
        return daemon
    except BaseException:
        if owns_store and store is not None:
            store.close()
        raise


def _report_to(paces: Sequence[ConsumerPace]) -> Callable[[FrameContext], None]:
    """The daemon's per-FrameSet callback that lets paced replays run on."""
    def on_frameset(ctx: FrameContext) -> None:
        for p in paces:
            p.done(ctx.frameset.t_ref_ns)
    return on_frameset


def replay_config(base: Config, session: Path, *, realtime: bool = True, loop: bool = False) -> Config:
    """``base`` with its devices replaced by one replay of ``session``."""
    dev = DeviceConfig(kind="replay", name=f"replay:{session.name}", file=session, realtime=realtime, loop=loop)
    return base.model_copy(update={"devices": [dev]})
