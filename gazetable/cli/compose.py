"""Wiring for the daemon commands: config -> devices, stages, store, Daemon.

This is the composition root's one place that knows which driver class serves which device
kind (the twin included, which only ``gazetable.cli`` may import) and which stages it builds;
where each runs and what it reads and writes is their spec (service/pipeline_spec.py). Drivers
still being written elsewhere are imported lazily, so a missing one is a clear message naming
the device rather than an import error at start-up.
"""

from __future__ import annotations

import importlib
import importlib.util
import logging
from collections.abc import Sequence
from pathlib import Path
from typing import Any

from gazetable.core.rig import Rig
from gazetable.drivers.base import Device
from gazetable.drivers.replay import ReplayDevice
from gazetable.service.config import Config, DeviceConfig
from gazetable.service.daemon import Daemon
from gazetable.service.pipeline import StoreStage
from gazetable.service.pipeline_spec import PipelineSpec, StageSpec, store_stage, table_stages
from gazetable.service.store import Store, open_store

logger = logging.getLogger(__name__)

TWIN_MODULE = "gazetable.drivers.twin.device"
DEFAULT_SCENARIO = "demo"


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
        # At sensor rate MJPG frames stay encoded until a stage looks at them (core/encoded.py); an
        # as-fast-as-possible replay (offline re-analysis) decodes in its capture threads, on the
        # spare core, and is paced by that as before
        return ReplayDevice(dev.file, realtime=dev.realtime, loop=bool(dev.loop), sensors=sensors, device_id=name,
                            encoded=dev.realtime)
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


def analysis_stages(config: Config, *, rig: Rig, store: Store | None, inbox: Any = None) -> list[StageSpec]:
    """Perception and attention, declared as the table's spec says (pipeline_spec.table_stages).
    Per-child object priors come from the store; cues and markers reach the episode stage through
    ``inbox`` (an ``EventInbox``, shared with the bus).
    """
    try:
        from gazetable.core.models import model_path, verify_model
        from gazetable.service.attention import AttentionStage, EpisodeStage, EventInbox, MapStage, ObjectsStage
        from gazetable.service.attention.prior import PriorBook
        from gazetable.service.attention.prepared import MapLabelsStage
        from gazetable.service.attention.saliency_stage import SaliencyStage
        from gazetable.service.perception import build_perception_stages
    except ImportError as exc:
        raise WiringError(f"perception/attention stages are not installed in this build ({exc})") from None
    path = model_path(data_dir=config.data_dir)
    verify_model(path)  # ModelError: names the file, the expected hash and `gazetable models fetch`
    # the selector's periodic checks of the other cameras run beside the perception thread
    face, selector, gaze = build_perception_stages(rig, model_path=path, background_checks=True)
    priors = PriorBook(store)
    table = [s.sensor_id for s in rig.by_role("table_depth")]
    table_id = table[0] if table else None
    return table_stages(face=face, selector=selector, gaze=gaze, objects=ObjectsStage(sensor_id=table_id),
                        map_=MapStage(), saliency=SaliencyStage(sensor_id=table_id),
                        map_labels=MapLabelsStage(), attention=AttentionStage(priors=priors),
                        episodes=EpisodeStage(inbox=inbox or EventInbox(), priors=priors))


def pipeline_for(*, store: Store | None, before: Sequence[StageSpec] = (), sinks: Sequence[StageSpec] = (),
                 **options: Any) -> PipelineSpec:
    """The daemon's spec: ``before`` (perception, attention), the store, then ``sinks``; ``options``
    are :class:`PipelineSpec`'s thread options (its defaults are the product's)."""
    stored = [store_stage(StoreStage(store))] if store is not None else []
    return PipelineSpec((*before, *stored, *sinks), **options)


def make_daemon(config: Config, *, devices: Sequence[Device] | None = None, store: Store | None = None,
                before: Sequence[StageSpec] = (), sinks: Sequence[StageSpec] = (), close_store: bool = True,
                spec: PipelineSpec | None = None) -> Daemon:
    """A daemon wired from ``config``: its rig, devices, the data directory's store and the
    pipeline ``spec`` (default: :func:`pipeline_for` of the store, ``before`` and ``sinks``)."""
    if spec is not None and (before or sinks):
        raise ValueError("make_daemon: give the stages either as a spec or as before/sinks, not both")
    rig = config.load_rig()
    owns_store = store is None
    if owns_store:
        store = open_store(config.data_dir)
    try:
        devs = list(devices) if devices is not None else build_devices(config, rig=rig)
        ids = sensor_ids_for(config, devs, rig)
        spec = spec if spec is not None else pipeline_for(store=store, before=before, sinks=sinks)
        return Daemon(config, devices=devs, spec=spec, store=store, rig=rig, sensor_ids=ids,
                      close_store=close_store)
    except BaseException:
        if owns_store and store is not None:
            store.close()
        raise


def replay_config(base: Config, session: Path, *, realtime: bool = True, loop: bool = False) -> Config:
    """``base`` with its devices replaced by one replay of ``session``."""
    dev = DeviceConfig(kind="replay", name=f"replay:{session.name}", file=session, realtime=realtime, loop=loop)
    return base.model_copy(update={"devices": [dev]})
