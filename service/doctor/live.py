"""The doctor inside the running service (``GET /doctor``): the same rows, from the service's own frames.

The devices are the daemon's (it holds them), so nothing is opened again: rate and drops come
from the capture threads' health, the face from what the face stage found (the tracked camera
every frame, the others at its periodic checks), size, exposure and depth from one frame per
sensor and second that :class:`DoctorStage` (a pipeline sink) looks at. The event box row is the
running box's heartbeat, the Zenoh listen rows this service's own bus.
"""

from __future__ import annotations

import collections
import logging
import threading
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from gazetable.core.rig import Rig
from gazetable.core.types import FrameSet
from gazetable.service.config import Config
from gazetable.service.doctor import checks
from gazetable.service.doctor.report import Report, Row, warned
from gazetable.service.doctor.sensors import (SensorStats, depth_valid, expected_streams, exposure, sensor_rows,
                                              table_mask)
from gazetable.service.stage import FrameContext

logger = logging.getLogger(__name__)

SAMPLE_EVERY_S = 1.0
KEEP = 5
FACE_RECENT_S = 10.0


@dataclass(frozen=True, slots=True)
class _Sample:
    width: int
    height: int
    luma: float
    clipped: float
    depth_valid: float | None
    table_in_view: bool


class DoctorStage:
    """A pipeline sink keeping, per sensor, a few frames' size, exposure and depth, and when a face was seen."""

    name = "doctor"

    def __init__(self, rig: Rig, *, sample_every_s: float = SAMPLE_EVERY_S) -> None:
        self.rig = rig
        self.sample_every_s = sample_every_s
        self._lock = threading.Lock()
        self._last: dict[str, float] = {}
        self._samples: dict[str, collections.deque[_Sample]] = collections.defaultdict(
            lambda: collections.deque(maxlen=KEEP))
        self._masks: dict[tuple[str, tuple[int, ...]], Any] = {}
        self.faces_s: dict[str, float] = {}
        self.started_s = time.monotonic()

    def process(self, frameset: FrameSet, ctx: FrameContext) -> None:
        now = time.monotonic()
        seen = set(ctx.faces) | set(ctx.camera_run.checked if ctx.camera_run is not None else ())
        for sid, f in frameset.frames.items():
            if sid in seen:
                self.faces_s[sid] = now
            if now - self._last.get(sid, -1e9) < self.sample_every_s:
                continue
            self._last[sid] = now
            luma, clipped = exposure(f.image)
            depth, mask = None, None
            if f.depth_mm is not None and sid in self.rig.sensors:
                key = (sid, f.depth_mm.shape)
                if key not in self._masks:
                    self._masks[key] = table_mask(self.rig, sid, f.depth_mm.shape)
                mask = self._masks[key]
                depth = depth_valid(f.depth_mm, mask)
            with self._lock:
                self._samples[sid].append(_Sample(f.image_shape[1], f.image_shape[0], luma, clipped, depth,
                                                  mask is not None))

    def close(self) -> None:
        """Nothing to release."""

    def stats(self, sid: str, health: Any) -> SensorStats:
        with self._lock:
            samples = list(self._samples.get(sid, ()))
        face, face_detail = None, ""
        spec = self.rig.sensors.get(sid)
        if spec is not None and spec.role == "face_cam":
            at = self.faces_s.get(sid)
            ago = time.monotonic() - (at if at is not None else self.started_s)
            face = at is not None and ago <= FACE_RECENT_S
            face_detail = f"seen {ago:.1f} s ago" if at is not None else f"not seen in {ago:.0f} s of running"
        if not samples:
            return SensorStats(sid, 0, face=face, face_detail=face_detail,
                               problem=(health.message or health.state) if health is not None else "no frame yet")
        depths = [x for x in samples if x.depth_valid is not None]
        last = samples[-1]
        return SensorStats(sid, len(samples), (last.width, last.height), health.fps if health is not None else 0.0,
                           health.drops if health is not None else 0, "",
                           sum(x.luma for x in samples) / len(samples), max(x.clipped for x in samples),
                           face, face_detail,
                           sum(x.depth_valid for x in depths) / len(depths) if depths else None,  # type: ignore[misc]
                           "on the table top" if depths and depths[-1].table_in_view else
                           "(table not in view: whole image)" if depths else "")


def live_report(config: Config, *, daemon: Any, stage: DoctorStage | None, serials: dict[str, str],
                box: Any = None, box_url: str = "") -> Report:
    """The doctor's rows for the running ``daemon`` (its devices, synchronizer and health); ``serials``:
    the configured devices' serials, for the rig's camera-swap check."""
    ids = list(daemon.synchronizer.sensor_ids)
    want = expected_streams(config, daemon.devices)
    health = daemon.health()
    rows: list[Row] = []
    for sid in ids:
        h = health.get(sid)
        st = stage.stats(sid, h) if stage is not None else SensorStats(
            sid, 1 if h is not None and h.fps > 0 else 0, fps=h.fps if h else 0.0, drops=h.drops if h else 0,
            problem=(h.message or h.state) if h else "no frame yet")
        if sid in want:
            rows += sensor_rows(st, want[sid])
    if box is not None:
        rows.append(checks.eventbox_health_row(box_url, box.health()))
    else:
        rows.append(warned("event box", "-", "none configured: trial markers come from the API only"))
    rows += checks.zenoh_rows(config.zenoh, own_listen=True)
    rows += [checks.model_row(config.data_dir), checks.data_dir_row(Path(config.data_dir)),
             checks.groups_row(config), checks.clock_row(real=checks.has_real_devices(config))]
    rows += checks.rig_rows(config, daemon.rig, serials=serials, sensor_ids=ids,
                            applied_ms={k: v / 1e6 for k, v in daemon.synchronizer.offsets_ns.items()})
    return Report(tuple(rows))
