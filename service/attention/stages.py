"""The attention stages of the daemon (service/stage.py protocol).

ObjectsStage (table + objects from depth unit 2) and MapStage (both depth units into the voxel
map) run with the saliency and map-label stages in the mapping thread (pipeline_spec.py);
AttentionStage (posterior over targets from ctx.gaze and what the mapping thread published) and
EpisodeStage (episodes, joint attention, prior learning) in the analysis thread. Bad input gives
"elsewhere" with low confidence (posterior.py); when the attention stage raises, the pipeline
logs and counts it and ``AttentionStage.on_error`` publishes "elsewhere" saying why.
"""

from __future__ import annotations

import logging
import queue
from typing import Mapping

import numpy as np

from gazetable.core.rig import Rig, SensorSpec
from gazetable.core.types import ELSEWHERE, AttentionEstimate, FrameSet, TableObject
from gazetable.service.attention.episodes import EpisodeTracker
from gazetable.service.attention.events import EventInbox
from gazetable.service.attention.gaze_error import ErrorModels
from gazetable.service.attention.heatmap import attention_heatmap, mean_in_boxes
from gazetable.service.attention.posterior import GazeErrorModel, TargetSet, posterior
from gazetable.service.attention.prepared import boxes_key
from gazetable.service.attention.prior import PriorBook, features
from gazetable.service.attention.robot_pose import RobotPoseInput
from gazetable.service.attention.saccades import SaccadeGate
from gazetable.service.attention.table import Blob, TablePlane, segment_objects, table_points
from gazetable.service.attention.tracker import ObjectTracker
from gazetable.service.attention.visibility import attended_points
from gazetable.service.attention.voxelmap import VoxelMap
from gazetable.service.mapping import static_targets
from gazetable.service.stage import AttentionMap, FrameContext, Periodic, SaliencyMap

logger = logging.getLogger(__name__)


def object_mass(points_mm: np.ndarray, weights: np.ndarray, objs: list[TableObject], *,
                margin_mm: float = 10.0) -> dict[str, float]:
    """Per-target share of the map's attention weight inside its extent box (seed 000's mass)."""
    total = float(weights.sum())
    out: dict[str, float] = {}
    for o in objs:  # a few targets; each test is vectorised over the points
        lo = np.asarray(o.centroid_mm) - np.asarray(o.extent_mm) / 2 - margin_mm
        hi = np.asarray(o.centroid_mm) + np.asarray(o.extent_mm) / 2 + margin_mm
        inside = np.all((points_mm >= lo) & (points_mm <= hi), axis=1)
        out[o.object_id] = float(weights[inside].sum()) / total if total > 0 else 0.0
    return out


def _depth_sensor(rig: Rig, role: str, sensor_id: str | None) -> SensorSpec | None:
    if sensor_id is not None:
        return rig.sensor(sensor_id)
    found = rig.by_role(role)  # type: ignore[arg-type]
    return found[0] if found else None


class ObjectsStage(Periodic):
    """Table plane, height map and tracked objects from the table depth unit's frames.

    Segments at most every ``period_s`` of FrameSet time; between updates the tracker's objects
    (and their staleness) are reported."""

    name = "objects"

    def __init__(self, *, sensor_id: str | None = None, stride: int = 2, tracker: ObjectTracker | None = None,
                 period_s: float = 0.0) -> None:
        self.sensor_id = sensor_id
        self.stride = stride
        self.tracker = tracker or ObjectTracker()
        self.plane: TablePlane | None = None
        self.period_s = period_s
        self._last_update_ns: int | None = None

    def process(self, frameset: FrameSet, ctx: FrameContext) -> None:
        spec = _depth_sensor(ctx.rig, "table_depth", self.sensor_id)
        if self.plane is None:
            self.plane = TablePlane(prior=ctx.rig.table_plane)
        t = frameset.t_ref_ns
        objs = self.tracker.objects(t)
        frame = frameset.frames.get(spec.sensor_id) if spec is not None else None
        has_depth = frame is not None and frame.depth_mm is not None and frame.depth_mm.ndim == 2
        if has_depth and self.due(t, self._last_update_ns):
            self._last_update_ns = t
            pts, rc = table_points(frame.depth_mm, spec.camera, spec.T_table_sensor, stride=self.stride)
            img = frame.image
            if img is not None and img.shape[:2] == frame.depth_mm.shape and img.ndim == 3:
                # one flat gather: ~5x cheaper than indexing (rows, cols) of the image
                flat = img.reshape(-1, img.shape[2])
                cols = flat[rc[:, 0] * img.shape[1] + rc[:, 1]].astype(np.float64)
            else:
                cols = np.full((pts.shape[0], 3), 128.0)
            self.plane.update(pts)
            blobs = segment_objects(pts, cols, self.plane, table_size_mm=ctx.rig.table_size_mm)
            objs = self.tracker.update(not_targets(blobs, ctx.rig), frameset.t_ref_ns)
        ctx.objects = objs + static_targets(ctx.rig, frameset.t_ref_ns)

    def set_label(self, object_id: str, label: str) -> None:
        """A therapist's label for a tracked object (the tracker keeps it for the id)."""
        self.tracker.set_label(object_id, label)

    def close(self) -> None:
        pass


def not_targets(blobs: list[Blob], rig: Rig, *, margin_mm: float = 40.0) -> list[Blob]:
    """Blobs outside the footprints of the rig's robot and therapist (the robot's base is no toy)."""
    feet = [(np.asarray(t.position_mm[:2], float), 0.5 * float(max(t.size_mm[:2])) + margin_mm)
            for t in rig.targets.values() if t.kind in ("robot", "therapist")]
    return [b for b in blobs if all(np.linalg.norm(np.asarray(b.centroid_mm[:2]) - c) > r for c, r in feet)]


class MapStage(Periodic):
    """Both depth units into the voxel map (erase-before-insert), the child's volume kept out.

    Updated at most every ``period_s`` of FrameSet time; in between the same points array is
    handed on (attention's caches key on it)."""

    name = "map"

    def __init__(self, *, voxel_mm: float = 6.0, stride: int = 4, head_radius_mm: float = 160.0,
                 period_s: float = 0.0) -> None:
        self.map = VoxelMap(voxel_mm=voxel_mm)
        self.stride = stride
        self.head_radius_mm = head_radius_mm
        self.period_s = period_s
        self._last_update_ns: int | None = None
        self._points: np.ndarray | None = None

    def process(self, frameset: FrameSet, ctx: FrameContext) -> None:
        t = frameset.t_ref_ns
        if self._points is not None and not self.due(t, self._last_update_ns):
            ctx.map_points_mm = self._points
            return
        self._last_update_ns = t
        head = np.asarray(ctx.gaze.origin_mm if ctx.gaze is not None else ctx.rig.child_eye_mm, dtype=float)
        if not np.all(np.isfinite(head)):
            head = np.asarray(ctx.rig.child_eye_mm, dtype=float)
        for spec in ctx.rig.sensors.values():
            if not spec.has_depth:
                continue
            f = frameset.frames.get(spec.sensor_id)
            if f is None or f.depth_mm is None:
                continue
            self.map.update(f.depth_mm, spec.camera, spec.T_table_sensor, stride=self.stride,
                            exclude_centre_mm=head, exclude_radius_mm=self.head_radius_mm)
        self._points = self.map.points()
        ctx.map_points_mm = self._points

    def close(self) -> None:
        pass


class AttentionStage:
    """Posterior over targets (seed 001 Eq. 3) from ctx.gaze, ctx.objects, the table's saliency and
    the prior; with the map's labelled points, attention over the map (visibility, seed 000)."""

    name = "attention"

    def __init__(self, *, priors: PriorBook | None = None, model: GazeErrorModel = GazeErrorModel(),
                 epsilon_deg: float = 15.0, theta_deg: float = 2.0, map_voxel_mm: float = 6.0,
                 heatmap_sensor: str | None = None, robot_pose: RobotPoseInput | None = None,
                 error_models: ErrorModels | None = None, saccades: SaccadeGate | None = None) -> None:
        self.priors = priors or PriorBook()
        self.robot_pose = robot_pose  # the robot's head from the bus (else the rig's point)
        # the gaze error by child and camera-relative yaw (None: ``model`` at the table yaw)
        self.error_models = error_models
        self.saccades = saccades  # "elsewhere" while the gaze is in flight (None: decided as any ray)
        self.model = model
        self.epsilon_deg, self.theta_deg = epsilon_deg, theta_deg
        self.map_voxel_mm = map_voxel_mm  # occluders must be 2 voxels nearer (see visibility.gap_mm)
        self.heatmap_sensor = heatmap_sensor  # e.g. "oak_table": a per-frame heatmap for the dashboard
        # the per-target saliency changes only when the saliency map or a box does
        self._sal: SaliencyMap | None = None  # held, so no other map can take its identity
        self._sal_key: tuple | None = None
        self._sal_targets = np.ones(0)

    def _saliency(self, sal: SaliencyMap | None, rig: Rig, objs: list[TableObject]) -> np.ndarray:
        """Each target's mean saliency in the table camera's view (1 each without a saliency map)."""
        if sal is None:
            return np.ones(len(objs))
        key = boxes_key(objs)
        if sal is self._sal and key == self._sal_key:
            return self._sal_targets.copy()
        self._sal = sal
        spec = rig.sensor(sal.sensor_id)
        h, w = sal.image.shape[:2]
        cam = spec.camera.scaled(w, h)
        c = np.array([o.centroid_mm for o in objs])
        p_cam = spec.T_table_sensor.inverse().apply(c)
        uv, front = cam.project(p_cam)
        half = np.array([0.5 * max(o.extent_mm[:2]) for o in objs]) * cam.fx / np.maximum(p_cam[:, 2], 1.0)
        boxes = np.c_[uv - half[:, None], uv + half[:, None]]
        s = mean_in_boxes(sal.image, boxes)
        s[~front | (s <= 0)] = float(sal.image.mean())  # out of the top view (robot, therapist): neutral
        self._sal_key, self._sal_targets = key, s.copy()
        return s

    def _heatmap(self, frameset: FrameSet, rig: Rig, pts: np.ndarray, w: np.ndarray,
                 labels: np.ndarray | None = None) -> np.ndarray:
        spec = rig.sensor(self.heatmap_sensor)
        f = frameset.frames.get(spec.sensor_id)
        img = f.image if f is not None and f.image is not None and f.image.ndim == 3 else None
        cam = spec.camera if img is None else spec.camera.scaled(img.shape[1], img.shape[0])
        return attention_heatmap(pts, w, cam, spec.T_table_sensor, image_bgr=img, splat_mm=self.map_voxel_mm,
                                 labels=labels)

    def process(self, frameset: FrameSet, ctx: FrameContext) -> None:
        objs = list(ctx.objects)
        if self.robot_pose is not None:  # the robot target where the robot says its head is
            objs = self.robot_pose.apply(objs)
            ctx.objects = objs
        if not objs:
            raise ValueError("no targets: nothing mapped yet and no static targets in the rig")
        prior_p = np.ones(len(objs))
        movable = [i for i, o in enumerate(objs) if o.kind == "object"]
        if movable:
            feats = np.array([features(objs[i].mean_uv, objs[i].size_mm) for i in movable])
            p = self.priors.get(ctx.child_code).probabilities(feats)
            prior_p[movable] = p * len(movable)  # static targets keep a neutral prior of 1
        ts = TargetSet(tuple(o.object_id for o in objs), np.array([o.centroid_mm for o in objs]),
                       np.array([0.5 * max(o.extent_mm) for o in objs]),
                       self._saliency(ctx.saliency, ctx.rig, objs), prior_p)
        g = ctx.gaze
        em = self.error_models
        model = em.for_child(ctx.child_code) if em is not None else self.model
        ray = em.at_camera_yaw(g, ctx.rig) if em is not None and g is not None else g
        est = posterior(ray, ts, model=model, t_ns=g.t_ns if g is not None else frameset.t_ref_ns)
        if self.saccades is not None and self.saccades.in_saccade(g):
            est = AttentionEstimate(est.t_ns, {ELSEWHERE: 1.0}, ELSEWHERE, 1.0, est.sensor_id, est.gaze_confidence)
        ctx.attention = est
        lab = ctx.map_labels
        if lab is None or not lab.points_mm.size or g is None or est.map_target == ELSEWHERE:
            return
        if lab.boxes_key != boxes_key(objs):
            raise ValueError("the map labels were made for other objects than attention's")
        sh, _ = model.sigma_deg(ray.head_yaw_deg)
        w = attended_points(lab.points_mm, np.asarray(g.origin_mm), np.asarray(g.direction),
                            epsilon_deg=self.epsilon_deg, theta_deg=self.theta_deg, sigma_deg=float(sh),
                            gap_mm=2.0 * self.map_voxel_mm, labels=lab.labels)
        hit = np.flatnonzero(w)  # points outside the cone or hidden add nothing to any mass
        heat = self._heatmap(frameset, ctx.rig, lab.points_mm, w, lab.labels) if self.heatmap_sensor else None
        ctx.attention_map = AttentionMap(lab.points_mm, w, object_mass(lab.points_mm[hit], w[hit], objs), heat)

    def on_error(self, frameset: FrameSet, ctx: FrameContext, error: str) -> None:
        """A frame attention failed on: "elsewhere", no confidence, and why (what the robot receives)."""
        g = ctx.gaze
        ctx.attention = AttentionEstimate(frameset.t_ref_ns, {ELSEWHERE: 1.0}, ELSEWHERE, 1.0,
                                          g.sensor_id if g else "", 0.0, error=f"attention failed: {error}")
        ctx.attention_map = None

    def close(self) -> None:
        pass


class EpisodeStage:
    """Episodes from ctx.attention; cues/markers from an EventInbox; confirmed fixations teach the prior."""

    name = "episodes"

    def __init__(self, *, inbox: EventInbox | None = None, priors: PriorBook | None = None,
                 tracker: EpisodeTracker | None = None) -> None:
        self.inbox = inbox or EventInbox()
        self.priors = priors or PriorBook()
        self.tracker = tracker or EpisodeTracker()
        self.tracker.confirm = self._confirm
        self._objects: Mapping[str, TableObject] = {}
        self._child: str | None = None
        # fixations a therapist confirmed (from any thread), learnt between frames on this stage's thread
        self._told: queue.SimpleQueue[tuple[str | None, tuple[float, float], float, list]] = queue.SimpleQueue()

    def learn_confirmed(self, child_code: str | None, mean_uv: tuple[float, float], size_mm: float, *,
                        others: list[tuple[tuple[float, float], float]]) -> None:
        """A fixation a therapist confirmed (a correction naming an object): the child's prior
        learns it before the next frame (thread-safe; the prior is this thread's)."""
        self._told.put((child_code, mean_uv, size_mm, list(others)))

    def _confirm(self, target_id: str) -> None:
        obj = self._objects.get(target_id)
        if obj is not None and obj.kind == "object":
            # the rest of the table makes the prior's fit a choice model (selection bias)
            others = [(o.mean_uv, o.size_mm) for o in self._objects.values()
                      if o.kind == "object" and o.object_id != target_id]
            self.priors.learn(self._child, obj.mean_uv, obj.size_mm, others=others)

    def process(self, frameset: FrameSet, ctx: FrameContext) -> None:
        self._objects = {o.object_id: o for o in ctx.objects}
        self._child = ctx.child_code
        while not self._told.empty():
            child, uv, size, others = self._told.get_nowait()
            self.priors.learn(child, uv, size, others=others)
        cues, markers = self.inbox.drain()
        for c in cues:
            self.tracker.on_cue(c)
        for m in markers:
            self.tracker.on_marker(m)
        valid = ctx.attention is not None and ctx.attention.gaze_confidence > 0
        ctx.episodes = self.tracker.update(ctx.attention, frameset.t_ref_ns, self._objects, valid=valid)

    def close(self) -> None:
        pass
