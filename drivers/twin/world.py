"""One twin table: scenario timeline + renderer + truth, producing every sensor's frame of an instant."""

from __future__ import annotations

import logging
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from gazetable.core.rig import Rig
from gazetable.core.types import Frame
from gazetable.drivers.twin.depthsim import simulate_depth
from gazetable.drivers.twin.scenario import Scenario, load_scenario
from gazetable.drivers.twin.scene import SceneRenderer
from gazetable.drivers.twin.timeline import Moment, Timeline
from gazetable.drivers.twin.truth import camera_truth, common_truth

logger = logging.getLogger(__name__)

DEFAULT_LATENCY_MS = {"face_right": 45.0, "face_centre": 38.0, "face_left": 52.0, "oak_child": 70.0, "oak_table": 66.0}


@dataclass(frozen=True, slots=True)
class SensorRender:
    sensor_id: str
    image: np.ndarray
    depth_mm: np.ndarray | None
    truth: dict
    latency_ns: int


class TwinWorld:
    """Renders a scenario at any scene time for the chosen sensors (all by default)."""

    def __init__(self, scenario: Scenario | str | Path, *, rig: Rig, seed: int = 0,
                 sensor_ids: list[str] | None = None, with_ids: bool = True, depth_gain: float | None = None) -> None:
        self.scenario = scenario if isinstance(scenario, Scenario) else load_scenario(scenario, rig=rig)
        self.rig = rig
        self.seed = int(seed)
        self.sensor_ids = list(sensor_ids or rig.sensors)
        rig.require(self.sensor_ids)
        self.with_ids = with_ids
        self.renderer = SceneRenderer(rig, seed=self.seed, ipd_mm=self.scenario.ipd_mm, sensor_ids=self.sensor_ids,
                                      depth_gain=depth_gain)
        self.timeline = Timeline(self.scenario, rig=rig, head=self.renderer.head, looks=self.renderer.looks, seed=self.seed)
        self.latency_ns = {sid: int(1e6 * self.scenario.led_latency_ms.get(sid, DEFAULT_LATENCY_MS.get(sid, 40.0)))
                           for sid in self.sensor_ids}
        self._rng = np.random.default_rng(np.random.SeedSequence([self.seed, 0xDE77]))

    def close(self) -> None:
        self.renderer.close()

    def moment(self, t_s: float) -> Moment:
        return self.timeline.at(t_s)

    def render(self, t_s: float) -> list[SensorRender]:
        """Every sensor's view of scene time ``t_s`` (one scene state for all: one scene clock)."""
        m = self.timeline.at(t_s)
        common = common_truth(m, scenario=self.scenario.name, seed=self.seed, head=self.renderer.head,
                              looks=self.renderer.looks)
        out = []
        for sid in self.sensor_ids:
            spec = self.rig.sensor(sid)
            img, idb, z = self.renderer.render(m.state, sid, with_ids=self.with_ids, with_z=spec.has_depth)
            depth = None
            if spec.has_depth and z is not None:
                depth = simulate_depth(z, fx_px=spec.camera.fx, rng=self._rng)
            truth = camera_truth(common, m, rig=self.rig, sensor_id=sid, id_buffer=idb,
                                 led_on=m.state.led_on.get(sid, False), latency_ns=self.latency_ns[sid])
            out.append(SensorRender(sid, img, depth, truth, self.latency_ns[sid]))
        return out

    def frames(self, t_s: float, *, seq: int, capture_ns: int) -> list[Frame]:
        """``Frame``s of scene time ``t_s``, captured at host time ``capture_ns`` and stamped with
        the sensor's latency added, as a host receives them; ``device_t_ns`` is the scene clock."""
        return [Frame(r.sensor_id, seq, capture_ns + r.latency_ns, r.image, r.depth_mm, r.truth, int(round(t_s * 1e9)))
                for r in self.render(t_s)]
