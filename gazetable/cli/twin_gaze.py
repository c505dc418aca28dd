"""The live twin with perception bypassed: gaze from the twin's true eye state plus a gaze error.

Two loaded cores cannot render five sensors *and* run face and gaze perception at the scenario's
frame rate, yet the robot client's trials need a child that reacts to live cues at real timing.
So ``gazetable run --gaze observation`` keeps everything downstream of perception real
(attention posterior, episodes, joint attention, store, bus) and replaces the face -> selector ->
gaze stages with :class:`TwinGazeStage`: each FrameSet's gaze is the twin's true binocular
visual axis at that frame, rotated by the observation twin's seed-002 error model
(``noise_scale`` x its sigma; 0 = exact), and the objects are the scenario's. The twin is still
rendered (one small sensor is enough) so frames, timing and the synchroniser are the real ones.

Ground truth never reaches a stage through ``Frame.truth`` (the runner strips it): the
:class:`TruthTap` device wrapper keeps the gaze part of each frame's truth, keyed by sensor and
sequence number, for this stage alone.
"""

from __future__ import annotations

import logging
import threading
from collections import OrderedDict
from typing import Any

import numpy as np

from gazetable.core.rig import Rig
from gazetable.core.types import Frame, FrameSet, GazeRay, TableObject, vec3
from gazetable.drivers.base import Device, StreamInfo
from gazetable.drivers.twin.device import TwinDevice
from gazetable.drivers.twin.observation import NoiseModel, perturb
from gazetable.service.attention.stages import static_targets
from gazetable.service.attention.table import bgr_to_uv
from gazetable.service.stage import FrameContext

logger = logging.getLogger(__name__)

KEEP_FRAMES = 512  # truths kept per tap: several seconds of frames, more than the pipeline lags


class TruthTap(Device):
    """A :class:`TwinDevice` whose frames pass through unchanged while their gaze truth is kept."""

    def __init__(self, twin: TwinDevice) -> None:
        self.twin = twin
        self.device_id = twin.device_id
        self._lock = threading.Lock()
        self._truth: OrderedDict[tuple[str, int], dict[str, Any]] = OrderedDict()

    def open(self) -> None:
        self.twin.open()

    def streams(self) -> list[StreamInfo]:
        return self.twin.streams()

    def handle_cue(self, cue: Any) -> None:
        self.twin.handle_cue(cue)

    def read(self, timeout_s: float = 1.0) -> list[Frame]:
        frames = self.twin.read(timeout_s)
        with self._lock:
            for f in frames:
                t = f.truth or {}
                head = t.get("head") or {}
                self._truth[(f.sensor_id, f.seq)] = {"gaze": t.get("gaze"), "present": bool(t.get("present")),
                                                    "head_yaw_deg": float(head.get("yaw_deg", 0.0)),
                                                    "blink": float(t.get("blink", 0.0)),
                                                    "objects": t.get("objects") or {}}
            while len(self._truth) > KEEP_FRAMES:
                self._truth.popitem(last=False)
        return frames

    def truth_of(self, sensor_id: str, seq: int) -> dict[str, Any] | None:
        with self._lock:
            return self._truth.get((sensor_id, seq))

    def close(self) -> None:
        self.twin.close()


class TwinGazeStage:
    """ctx.gaze from the tapped twin's true eyes (plus the error model) and ctx.objects from its scenario."""

    name = "gaze"

    def __init__(self, taps: list[TruthTap], *, rig: Rig, noise_scale: float = 1.0, seed: int = 0,
                 blink_closed: float = 0.6) -> None:
        if not taps:
            raise ValueError("--gaze observation needs a twin device in the config (devices[].kind = \"twin\")")
        if noise_scale < 0:
            raise ValueError(f"--gaze-noise must be >= 0, not {noise_scale}")
        self.taps = taps
        self.noise = NoiseModel()
        self.noise_scale = float(noise_scale)
        self.rng = np.random.default_rng(seed)
        self.blink_closed = blink_closed
        objs = [o for tap in taps for o in tap.twin.scenario.objects]
        # the same chroma feature the objects stage measures (the per-child prior learns on it)
        uv = bgr_to_uv(np.array([o.colour_rgb[::-1] for o in objs]) * 255.0) if objs else np.zeros((0, 2))
        # "red_box" -> "red box": the caption and the robot's prompts name objects by label
        self._objects = [(o.object_id, o.object_id.replace("_", " "), (float(uv[i, 0]), float(uv[i, 1])))
                         for i, o in enumerate(objs)]
        self._labels: dict[str, str] = {}  # the therapist's, by object id
        self._last_objects: list[TableObject] = []
        self.frames_without_truth = 0

    def _truth(self, frameset: FrameSet) -> tuple[str, dict[str, Any]] | None:
        for sid, f in frameset.frames.items():
            for tap in self.taps:
                t = tap.truth_of(sid, f.seq)
                if t is not None:
                    return sid, t
        return None

    def _table_objects(self, t_ns: int, truth_objects: dict[str, Any]) -> list[TableObject]:
        """The scenario's objects where the twin has them now (moves included), as the objects stage would."""
        out = []
        for oid, label, uv in self._objects:
            o = truth_objects.get(oid)
            if o is None:
                continue
            size = np.asarray(o["size_mm"], dtype=np.float64)
            out.append(TableObject(oid, self._labels.get(oid, label), vec3(o["centre_mm"]), vec3(size), uv,
                                   float(np.linalg.norm(size)), t_ns))
        return out

    def set_label(self, object_id: str, label: str) -> None:
        """A therapist's label, shown (and published) for that object from the next FrameSet."""
        if not label.strip():
            raise ValueError(f"object {object_id!r}: empty label")
        self._labels[object_id] = label.strip()

    def process(self, frameset: FrameSet, ctx: FrameContext) -> None:
        t_ns = frameset.t_ref_ns
        found = self._truth(frameset)
        if found is None:
            self.frames_without_truth += bool(frameset.frames)  # an empty tick (all missing) is not a fault
            if frameset.frames and (self.frames_without_truth in (1, 100) or self.frames_without_truth % 1000 == 0):
                logger.warning("gaze (observation): %d frameset(s) without twin truth", self.frames_without_truth)
            ctx.gaze = None
            # a FrameSet without the twin's frame (late, or unplugged): the table is as last seen,
            # as the objects stage's tracker keeps it
            ctx.objects = self._last_objects + static_targets(ctx.rig, t_ns)
            return
        sid, t = found
        self._last_objects = self._table_objects(t_ns, t["objects"])
        ctx.objects = self._last_objects + static_targets(ctx.rig, t_ns)
        gaze = t["gaze"]
        if not t["present"] or gaze is None or t["blink"] >= self.blink_closed:
            ctx.gaze = None  # away or eyes shut: no usable gaze, as perception would report
            return
        d = np.asarray(gaze["direction"], dtype=np.float64)
        if self.noise_scale > 0:
            sh, sv = self.noise.sigma_deg(t["head_yaw_deg"])
            d = perturb(d[None], self.rng.normal(0.0, 1.0, 1) * sh * self.noise_scale,
                        self.rng.normal(0.0, 1.0, 1) * sv * self.noise_scale)[0]
        ctx.gaze = GazeRay(t_ns, vec3(gaze["origin_mm"]), vec3(d), 0.9, sid, "face",
                           head_yaw_deg=t["head_yaw_deg"])

    def close(self) -> None:
        pass
