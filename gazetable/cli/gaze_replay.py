"""Wiring for replaying a gaze session (a DREAM import): its rays drive attention and episodes.

There is no video, so no perception: :class:`GazeSessionStage` sets each FrameSet's gaze to
the recorded ray of its frame, and attention decides against the rig's targets (robot,
therapist; DREAM records no table objects). Everything after that is the service's own:
episodes, store, bus, dashboard and the summary at the end.
"""

from __future__ import annotations

import logging
from pathlib import Path
from typing import Any

from gazetable.core.rig import Rig
from gazetable.core.types import FrameSet
from gazetable.drivers.gaze_replay import GazeSessionDevice
from gazetable.service.attention.stages import static_targets
from gazetable.service.config import Config
from gazetable.service.pipeline_spec import ANALYSIS, StageSpec
from gazetable.service.stage import FrameContext, Stage

logger = logging.getLogger(__name__)

DREAM_SENSOR = "oak_child"  # the rig sensor whose camera frame DREAM coordinates are taken in (import-dream)


class GazeSessionStage:
    """ctx.gaze from the gaze session device's recorded ray of this FrameSet's frame."""

    name = "gaze"

    def __init__(self, devices: list[GazeSessionDevice]) -> None:
        self.devices = devices

    def process(self, frameset: FrameSet, ctx: FrameContext) -> None:
        ctx.objects = static_targets(ctx.rig, frameset.t_ref_ns)
        for dev in self.devices:
            f = frameset.frames.get(dev.sensor_id)
            ray = dev.ray(f.seq) if f is not None else None
            if ray is not None:
                ctx.gaze = ray if ray.source != "none" else None
                return
        ctx.gaze = None  # an empty tick (the device late or done): no gaze this FrameSet

    def close(self) -> None:
        pass


def gaze_session_paths(config: Config) -> list[Path]:
    """The configured replays that are gaze sessions."""
    from gazetable.drivers.gaze_replay import is_gaze_session

    return [d.file for d in config.devices if d.kind == "replay" and d.file is not None and is_gaze_session(d.file)]


def gaze_session_stages(config: Config, *, rig: Rig, store: Any, inbox: Any) -> tuple[list[Any], list[StageSpec]]:
    """The gaze session devices (one per configured replay of one) and the stages they drive, all
    in the analysis thread (the recorded gaze and the rig's targets, then attention and episodes)."""
    from gazetable.service.attention import AttentionStage, EpisodeStage
    from gazetable.service.attention.prior import PriorBook

    paths = gaze_session_paths(config)
    if len(paths) != len(config.devices):
        raise ValueError("a gaze session (DREAM import) replays on its own: the config lists other devices too")
    spec = rig.sensor(DREAM_SENSOR)
    devices = [GazeSessionDevice(d.file, sensor_id=spec.sensor_id, role=spec.role, realtime=d.realtime,
                                 loop=bool(d.loop), device_id=config.device_name(i))
               for i, d in enumerate(config.devices)]
    priors = PriorBook(store)
    return devices, [
        StageSpec(GazeSessionStage(devices), ANALYSIS, writes=("gaze", "objects")),
        StageSpec(AttentionStage(priors=priors), ANALYSIS, reads=("gaze", "objects"), writes=("attention", "attention_map")),
        StageSpec(EpisodeStage(inbox=inbox, priors=priors), ANALYSIS, reads=("attention", "objects"), writes=("episodes",)),
    ]


def gaze_session_config(config: Config, *, rig: Rig) -> Config:
    """``config`` with each gaze session replay's stream spelled out (the rig sensor DREAM was
    measured from, at the session's frame rate: the daemon's FrameSets tick with it) and, when
    the config names no child, the session's participant as a pseudonymous code (``DREAM-37``)."""
    from gazetable.drivers.dream_session import load_gaze_session
    from gazetable.drivers.gaze_replay import BLANK_PX, is_gaze_session
    from gazetable.service.config import StreamConfig

    spec = rig.sensor(DREAM_SENSOR)
    devices, code = [], config.session.child_code
    for d in config.devices:
        if d.kind == "replay" and d.file is not None and is_gaze_session(d.file):
            gs = load_gaze_session(d.file)
            pid = (gs.meta.get("participant") or {}).get("id")
            if code is None and pid is not None and str(pid).replace("-", "").replace("_", "").isalnum():
                code = f"DREAM-{pid}"[:32]
            d = d.model_copy(update={"streams": [StreamConfig(sensor_id=spec.sensor_id, role=spec.role,
                                                              width=BLANK_PX[1], height=BLANK_PX[0],
                                                              fps=gs.frame_rate)]})
        devices.append(d)
    return config.model_copy(update={"devices": devices,
                                     "session": config.session.model_copy(update={"child_code": code})})
