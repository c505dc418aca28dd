"""One twin table: scenario timeline + renderer + truth, producing every sensor's frame of an instant.

Depth for the depth units comes from the renderer's z buffer through :func:`simulate_depth`:
noise grows with the square of depth as in a stereo pair (sigma_z = z^2 sigma_d / (f b)), pixels at
depth edges drop out (the matcher fails across occlusion boundaries, with ragged borders), a small
share of random holes appears; out-of-range depths are 0.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

from gazetable.core.rig import Rig
from gazetable.core.types import Frame
from gazetable.drivers.twin.head import DEPTH_GAIN, build_head
from gazetable.drivers.twin.scenario import Scenario, load_scenario
from gazetable.drivers.twin.scene import SceneRenderer
from gazetable.drivers.twin.timeline import Moment, Timeline
from gazetable.drivers.twin.truth import camera_truth, common_truth

logger = logging.getLogger(__name__)


def simulate_depth(z_mm: np.ndarray, *, fx_px: float, rng: np.random.Generator, baseline_mm: float = 75.0,
                   disparity_sigma_px: float = 0.08, min_mm: float = 200.0, max_mm: float = 8000.0,
                   edge_jump_mm: float = 40.0, hole_rate: float = 0.004) -> np.ndarray:
    """uint16 depth (mm) from float camera z (mm, 0 = nothing rendered)."""
    z = np.asarray(z_mm, dtype=np.float32)
    valid = (z >= min_mm) & (z <= max_mm)
    sigma = (z * z) * (disparity_sigma_px / (fx_px * baseline_mm))
    noisy = z + rng.standard_normal(z.shape, dtype=np.float32) * sigma
    # Depth discontinuities: the max-min over a 3x3 window exceeds the jump.
    zmax = cv2.dilate(z, np.ones((3, 3), np.uint8))
    zmin = cv2.erode(np.where(valid, z, 1e6).astype(np.float32), np.ones((3, 3), np.uint8))
    edge = (zmax - zmin) > edge_jump_mm
    # Ragged borders: widen the edge band by a random 0-2 px.
    wide = cv2.dilate(edge.astype(np.uint8), np.ones((5, 5), np.uint8)).astype(bool)
    edge |= wide & (rng.random(z.shape) < 0.5)
    holes = rng.random(z.shape) < hole_rate
    keep = valid & ~edge & ~holes
    out = np.zeros(z.shape, np.uint16)
    out[keep] = np.clip(np.rint(noisy[keep]), 1, 65535).astype(np.uint16)
    return out


DEFAULT_LATENCY_MS = {"face_right": 45.0, "face_centre": 38.0, "face_left": 52.0, "oak_child": 70.0, "oak_table": 66.0}
# A scenario's ``latency_ms = "drawn"``: per seed, uniform in these ranges (ms) by sensor role;
# an OAK's colour and depth are one synced frame, so they share one latency.
DRAWN_LATENCY_MS = {"face_cam": (20.0, 120.0), "child_depth": (30.0, 80.0), "table_depth": (30.0, 80.0)}


def sensor_latencies_ns(scenario: Scenario, rig: Rig, sensor_ids: list[str], *, seed: int) -> dict[str, int]:
    """Each sensor's lag of its frame stamps behind the exposure: the scenario's, drawn, or the default."""
    rng = np.random.default_rng(np.random.SeedSequence([int(seed), 0x1A7E]))
    drawn = {sid: float(rng.uniform(*DRAWN_LATENCY_MS[rig.sensor(sid).role])) for sid in sorted(rig.sensors)}
    out = {}
    for sid in sensor_ids:
        ms = scenario.led_latency_ms.get(sid)
        if ms is None:
            ms = drawn[sid] if scenario.led_latency_drawn else DEFAULT_LATENCY_MS.get(sid, 40.0)
        out[sid] = int(round(1e6 * ms))
    return out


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
        sc = self.scenario
        head = build_head(sc.ipd_mm, depth_gain=DEPTH_GAIN if depth_gain is None else float(depth_gain),
                          identity=sc.identity, lower_face_scale=sc.lower_face_scale,
                          eyeball_radius_mm=sc.eyeball_radius_mm)
        self.renderer = SceneRenderer(rig, seed=self.seed, sensor_ids=self.sensor_ids, head=head)
        self.timeline = Timeline(self.scenario, rig=rig, head=self.renderer.head, looks=self.renderer.looks, seed=self.seed)
        self.latency_ns = sensor_latencies_ns(self.scenario, rig, self.sensor_ids, seed=self.seed)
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
            truth = camera_truth(common, rig=self.rig, sensor_id=sid, id_buffer=idb,
                                 led_on=m.state.led_on.get(sid, False), latency_ns=self.latency_ns[sid])
            out.append(SensorRender(sid, img, depth, truth, self.latency_ns[sid]))
        return out

    def frames(self, t_s: float, *, seq: int, capture_ns: int) -> list[Frame]:
        """``Frame``s of scene time ``t_s``, captured at host time ``capture_ns`` and stamped with
        the sensor's latency added, as a host receives them; ``device_t_ns`` is the scene clock."""
        return [Frame(r.sensor_id, seq, capture_ns + r.latency_ns, r.image, r.depth_mm, r.truth, int(round(t_s * 1e9)))
                for r in self.render(t_s)]
