"""Wiring for the daemon commands: config -> devices, stages, store, Daemon.

This is the composition root's one place that knows which driver class serves which device
kind (the twin included, which only ``gazetable.cli`` may import) and which stages run in
which order. Drivers still being written elsewhere are imported lazily, so a missing one is a
clear message naming the device rather than an import error at start-up.
"""

from __future__ import annotations

import importlib
import importlib.util
import logging
from collections.abc import Callable, Mapping, Sequence
from pathlib import Path
from typing import Any, Literal

from gazetable.core.rig import Rig
from gazetable.drivers.base import Device
from gazetable.drivers.pace import ConsumerPace
from gazetable.drivers.replay import ReplayDevice
from gazetable.drivers.session_format import SessionFormatError, read_manifest
from gazetable.service.config import Config, DeviceConfig
from gazetable.service.daemon import MAPPING_STAGES, SYNC_WAIT_FOR, Daemon
from gazetable.service.pipeline import StoreStage
from gazetable.service.stage import FrameContext, Stage
from gazetable.service.store import Store, open_store

logger = logging.getLogger(__name__)

TWIN_MODULE = "gazetable.drivers.twin.device"
DEFAULT_SCENARIO = "demo"
HEAVY_PERIOD_S = 0.2  # objects, voxel-map and table-saliency update period (bench/end_to_end.py measured why)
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


def build_device(dev: DeviceConfig, *, name: str, rig: Rig) -> Device:
    """One device from its config entry (``name`` is its id in logs and health)."""
    what = f"devices[{name}] ({dev.kind})"
    if dev.kind == "replay":
        assert dev.file is not None  # the config model requires it
        sensors = [s.sensor_id for s in dev.streams] or None
        # At sensor rate MJPG frames stay encoded until a stage looks at them (core/encoded.py); a
        # replay without real-time pacing (offline re-analysis) decodes in its capture threads, on
        # the spare core, and is paced by the pipeline (drivers/pace.py): every FrameSet is processed
        pace = None if dev.realtime else ConsumerPace(lead_ns=_pace_lead_ns(dev.file))
        return ReplayDevice(dev.file, realtime=dev.realtime, loop=bool(dev.loop), sensors=sensors, device_id=name,
                            encoded=dev.realtime, pace=pace)
    if dev.kind == "twin":
        twin = _driver(TWIN_MODULE, "TwinDevice", what)
        return twin(dev.scenario or DEFAULT_SCENARIO, rig=rig, seed=dev.seed, realtime=dev.realtime,
                    loop=dev.loop is not False, sensor_ids=[s.sensor_id for s in dev.streams] or None,
                    device_id=name)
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


def build_devices(config: Config, *, rig: Rig) -> list[Device]:
    return [build_device(d, name=config.device_name(i), rig=rig) for i, d in enumerate(config.devices)]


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
                    child_params: Mapping[str, Any] | None = None) -> list[Stage]:
    """Perception and attention in pipeline order: face -> selector -> gaze -> objects -> map ->
    attention -> episodes. Per-child object priors come from the store; cues and markers reach
    the episode stage through ``inbox`` (an ``EventInbox``, shared with the bus); the robot's
    head poses reach attention through ``robot_pose`` (a ``RobotPoseInput``, fed by the bus).
    ``child_params``: per-child gaze model parameters (``GazeModelParams`` by child code) the
    gaze stage uses for those children (and the posterior expects their calibrated gaze error).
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
    # Objects and the map at 5 Hz: the table changes slowly, and two cores must keep the gaze path at 30 Hz.
    # The daemon runs these four in its stage-mapping thread (service/daemon.py MAPPING_STAGES).
    return [face, selector, gaze, ObjectsStage(sensor_id=table[0] if table else None, period_s=HEAVY_PERIOD_S),
            MapStage(period_s=HEAVY_PERIOD_S), SaliencyStage(sensor_id=table[0] if table else None, period_s=HEAVY_PERIOD_S),
            MapLabelsStage(),
            AttentionStage(priors=priors, saliency_period_s=HEAVY_PERIOD_S, robot_pose=robot_pose,
                           error_models=ErrorModels(c for c, p in (child_params or {}).items() if p.calibrated),
                           saccades=SaccadeGate()),
            EpisodeStage(inbox=inbox or EventInbox(), priors=priors)]


def build_stages(config: Config, *, rig: Rig, store: Store | None, before: Sequence[Stage] = (),
                 sinks: Sequence[Stage] = ()) -> list[Stage]:
    """The pipeline in its order: ``before`` (perception, attention), the store, then ``sinks``."""
    stages: list[Stage] = [*before]
    if store is not None:
        stages.append(StoreStage(store))
    return stages + [*sinks]


def make_daemon(config: Config, *, devices: Sequence[Device] | None = None, store: Store | None = None,
                before: Sequence[Stage] = (), sinks: Sequence[Stage] = (), open_db: bool = True,
                close_store: bool = True, mapping_stages: Sequence[str] = MAPPING_STAGES,
                sync_wait_for: Literal["all", "reference"] = SYNC_WAIT_FOR,
                thread_nice: dict[str, int] | None = None, gc_freeze: bool = True) -> Daemon:
    """A daemon wired from ``config``: its rig, devices, stages and the data directory's store.

    ``mapping_stages``: the stages of the daemon's third thread (``()``: all in the analysis thread,
    the benchmarks' baseline). ``sync_wait_for``: the synchronizer's policy (``"all"``: the
    benchmarks' baseline). ``thread_nice``: the daemon's per-thread-kind nice increments (None:
    its defaults; {}: none, the benchmarks' baseline). ``gc_freeze``: as the daemon's (False: the
    benchmarks' baseline).
    """
    rig = config.load_rig()
    owns_store = store is None and open_db
    if owns_store:
        store = open_store(config.data_dir)
    try:
        devs = list(devices) if devices is not None else build_devices(config, rig=rig)
        ids = sensor_ids_for(config, devs, rig)
        stages = build_stages(config, rig=rig, store=store, before=before, sinks=sinks)
        paces = [d.pace for d in devs if isinstance(d, ReplayDevice) and d.pace is not None]
        daemon = Daemon(config, devices=devs, stages=stages, store=store, rig=rig, sensor_ids=ids,
                        close_store=close_store, mapping_stages=mapping_stages, sync_wait_for=sync_wait_for,
                        thread_nice=thread_nice, gc_freeze=gc_freeze,
                        on_frameset=_report_to(paces) if paces else None)
        if paces:  # the replay waits for the pipeline: its pauses are no stall, its stamps lag the host clock
            daemon.synchronizer.host_clock = False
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
