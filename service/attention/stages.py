"""The attention stages of the daemon (service/stage.py protocol).

Order: ObjectsStage (table + objects from depth unit 2) -> MapStage (both depth units into the
voxel map) -> AttentionStage (posterior over targets from ctx.gaze) -> EpisodeStage (episodes,
joint attention, prior learning). Bad input never raises out of a stage: the attention stage
answers "elsewhere" with low confidence and says why in ``ctx.extras["attention_reason"]``.
"""

from __future__ import annotations

import logging
from typing import Mapping

import numpy as np

from gazetable.core.rig import Rig, SensorSpec
from gazetable.core.types import ELSEWHERE, AttentionEstimate, FrameSet, TableObject, vec3
from gazetable.service.attention.episodes import EpisodeTracker
from gazetable.service.attention.events import EventInbox
from gazetable.service.attention.gaze_error import ErrorModels
from gazetable.service.attention.heatmap import attention_heatmap, mean_in_boxes, saliency_map
from gazetable.service.attention.posterior import GazeErrorModel, TargetSet, posterior
from gazetable.service.attention.prepared import DEFAULT_TABLE_MARGIN_MM, above_table, point_labels
from gazetable.service.attention.prepared import boxes_key as _boxes_key
from gazetable.service.attention.prior import PriorBook, features
from gazetable.service.attention.robot_pose import RobotPoseInput
from gazetable.service.attention.saccades import SaccadeGate
from gazetable.service.attention.table import TablePlane, segment_objects, table_points
from gazetable.service.attention.tracker import ObjectTracker
from gazetable.service.attention.visibility import attended_points
from gazetable.service.attention.voxelmap import VoxelMap
from gazetable.service.stage import FrameContext

logger = logging.getLogger(__name__)


def static_targets(rig: Rig, t_ns: int) -> list[TableObject]:
    """The rig's robot head, therapist and named areas as TableObjects."""
    out = []
    for t in rig.targets.values():
        ext = np.asarray(t.size_mm, dtype=float)
        out.append(TableObject(t.target_id, t.label or t.target_id, vec3(t.position_mm), vec3(ext), (0.0, 0.0),
                               float(np.linalg.norm(ext)), t_ns, t.kind if t.kind != "object" else "area"))
    return out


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


class ObjectsStage:
    """Table plane, height map and tracked objects from the table depth unit's frames."""

    name = "objects"

    def __init__(self, *, sensor_id: str | None = None, stride: int = 2, tracker: ObjectTracker | None = None,
                 period_s: float = 0.0) -> None:
        self.sensor_id = sensor_id
        self.stride = stride
        self.tracker = tracker or ObjectTracker()
        self.plane: TablePlane | None = None
        # The table changes slowly: segmenting at e.g. 5 Hz (period_s=0.2) frees CPU for the 30 Hz
        # gaze path; between updates the tracker's objects (and their staleness) are reported.
        self.period_ns = int(period_s * 1e9)
        self._last_update_ns: int | None = None

    def process(self, frameset: FrameSet, ctx: FrameContext) -> None:
        spec = _depth_sensor(ctx.rig, "table_depth", self.sensor_id)
        if self.plane is None:
            self.plane = TablePlane(prior=ctx.rig.table_plane)
        t = frameset.t_ref_ns
        objs = self.tracker.objects(t)
        frame = frameset.frames.get(spec.sensor_id) if spec is not None else None
        due = self._last_update_ns is None or t - self._last_update_ns >= self.period_ns or t < self._last_update_ns
        if due and frame is not None and frame.depth_mm is not None and frame.depth_mm.ndim == 2:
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
            objs = self.tracker.update(blobs, frameset.t_ref_ns)
        ctx.objects = objs + static_targets(ctx.rig, frameset.t_ref_ns)

    def close(self) -> None:
        pass


class MapStage:
    """Both depth units into the voxel map (erase-before-insert), the child's volume kept out."""

    name = "map"

    def __init__(self, *, voxel_mm: float = 6.0, stride: int = 4, head_radius_mm: float = 160.0,
                 period_s: float = 0.0) -> None:
        self.map = VoxelMap(voxel_mm=voxel_mm)
        self.stride = stride
        self.head_radius_mm = head_radius_mm
        # The map is slow-moving: updating it at e.g. 5 Hz (period_s=0.2) and handing the same
        # points to attention in between costs nothing in accuracy of the 30 Hz gaze path.
        self.period_ns = int(period_s * 1e9)
        self._last_update_ns: int | None = None
        self._points: np.ndarray | None = None

    def process(self, frameset: FrameSet, ctx: FrameContext) -> None:
        t = frameset.t_ref_ns
        last = self._last_update_ns
        if self._points is not None and last is not None and 0 <= t - last < self.period_ns:
            ctx.extras["map_points_mm"] = self._points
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
        ctx.extras["map_points_mm"] = self._points

    def close(self) -> None:
        pass


class AttentionStage:
    """Posterior over targets (seed 001 Eq. 3) from ctx.gaze, ctx.objects, saliency and the prior."""

    name = "attention"

    def __init__(self, *, priors: PriorBook | None = None, model: GazeErrorModel = GazeErrorModel(),
                 saliency_sensor: str | None = None, epsilon_deg: float = 15.0, theta_deg: float = 2.0,
                 map_voxel_mm: float = 6.0, heatmap_sensor: str | None = None,
                 table_margin_mm: float = DEFAULT_TABLE_MARGIN_MM, saliency_period_s: float = 0.0,
                 robot_pose: RobotPoseInput | None = None, error_models: ErrorModels | None = None,
                 saccades: SaccadeGate | None = None) -> None:
        self.priors = priors or PriorBook()
        self.saccades = saccades  # "elsewhere" while the gaze is in flight (None: decided as any ray)
        self.robot_pose = robot_pose  # the robot's head from the bus (else the rig's point)
        # the gaze error by child and camera-relative yaw (None: ``model`` at the table yaw)
        self.error_models = error_models
        self.model = model
        self.saliency_sensor = saliency_sensor
        self.epsilon_deg, self.theta_deg = epsilon_deg, theta_deg
        self.map_voxel_mm = map_voxel_mm  # occluders must be 2 voxels nearer (see visibility.gap_mm)
        self.errors = 0
        self.table_margin_mm = table_margin_mm
        self.heatmap_sensor = heatmap_sensor  # e.g. "oak_table": a per-frame heatmap for the dashboard
        # The table's saliency (~4.5 ms a 640x400 frame) changes as slowly as the objects: with
        # saliency_period_s=0.2 it is recomputed at 5 Hz, the per-target means when it or a box changes.
        self.saliency_period_ns = int(saliency_period_s * 1e9)
        self._sal: np.ndarray | None = None
        self._sal_t_ns = 0
        # Per-frame work that only changes when the map (5 Hz), the objects or the saliency do is
        # cached on the identity of its inputs (MapStage hands out the same array between updates).
        self._sal_version = 0  # counters, not id(): a freed array's id can come back
        self._map_version = 0
        self._sal_key: tuple | None = None
        self._sal_targets = np.ones(0)
        self._map_src: np.ndarray | None = None
        self._map_above = np.zeros((0, 3))
        self._labels_key: tuple | None = None
        self._labels = np.zeros(0, np.int64)

    def _saliency(self, frameset: FrameSet, rig: Rig, objs: list[TableObject],
                  published: object = None) -> np.ndarray:
        spec = _depth_sensor(rig, "table_depth", self.saliency_sensor)
        if spec is None:
            return np.ones(len(objs))
        f = frameset.frames.get(spec.sensor_id)
        shape = f.image_shape if f is not None else ()  # not f.image: that decodes an MJPG frame each time
        if isinstance(published, tuple) and isinstance(published[0], np.ndarray):
            # a SaliencyStage's map (the daemon's mapping thread): taken as it is, never recomputed here
            if published[0] is not self._sal:
                self._sal, self._sal_t_ns = published
                self._sal_version += 1
            shape = (*self._sal.shape[:2], 3)
        elif len(shape) != 3:
            return np.ones(len(objs))
        elif (self._sal is None or self._sal.shape != shape[:2]
                or not 0 <= frameset.t_ref_ns - self._sal_t_ns < self.saliency_period_ns):
            self._sal, self._sal_t_ns = saliency_map(f.image), frameset.t_ref_ns
            self._sal_version += 1
        sal = self._sal
        key = (self._sal_version, spec.sensor_id, _boxes_key(objs))
        if key == self._sal_key:
            return self._sal_targets.copy()
        cam = spec.camera.scaled(shape[1], shape[0])
        c = np.array([o.centroid_mm for o in objs])
        p_cam = spec.T_table_sensor.inverse().apply(c)
        uv, front = cam.project(p_cam)
        half = np.array([0.5 * max(o.extent_mm[:2]) for o in objs]) * cam.fx / np.maximum(p_cam[:, 2], 1.0)
        boxes = np.c_[uv - half[:, None], uv + half[:, None]]
        s = mean_in_boxes(sal, boxes)
        s[~front | (s <= 0)] = float(sal.mean())  # out of the top view (robot, therapist): neutral
        self._sal_key, self._sal_targets = key, s.copy()
        return s

    def _above_table(self, pts: np.ndarray, rig: Rig) -> np.ndarray:
        """The map points above the table top (the top is background), once per map update."""
        if pts is not self._map_src:
            self._map_above = above_table(pts, rig, margin_mm=self.table_margin_mm)
            self._map_src = pts  # held, so no other array can take its identity
            self._map_version += 1
        return self._map_above

    def _point_labels(self, pts: np.ndarray, objs: list[TableObject]) -> np.ndarray:
        key = (self._map_version, _boxes_key(objs))
        if key != self._labels_key:
            self._labels_key, self._labels = key, point_labels(pts, objs)
        return self._labels

    def _heatmap(self, frameset: FrameSet, rig: Rig, pts: np.ndarray, w: np.ndarray,
                 labels: np.ndarray | None = None) -> np.ndarray:
        spec = rig.sensor(self.heatmap_sensor)
        f = frameset.frames.get(spec.sensor_id)
        img = f.image if f is not None and f.image is not None and f.image.ndim == 3 else None
        cam = spec.camera if img is None else spec.camera.scaled(img.shape[1], img.shape[0])
        return attention_heatmap(pts, w, cam, spec.T_table_sensor, image_bgr=img, splat_mm=self.map_voxel_mm,
                                 labels=labels)

    def process(self, frameset: FrameSet, ctx: FrameContext) -> None:
        t_ns = frameset.t_ref_ns
        try:
            objs = list(ctx.objects) or static_targets(ctx.rig, t_ns)
            if self.robot_pose is not None:
                objs = self.robot_pose.apply(objs)
            ctx.objects = objs
            if not objs:
                raise ValueError("no targets")
            prior_p = np.ones(len(objs))
            movable = [i for i, o in enumerate(objs) if o.kind == "object"]
            if movable:
                feats = np.array([features(objs[i].mean_uv, objs[i].size_mm) for i in movable])
                p = self.priors.get(ctx.child_code).probabilities(feats)
                prior_p[movable] = p * len(movable)  # static targets keep a neutral prior of 1
            ts = TargetSet(tuple(o.object_id for o in objs), np.array([o.centroid_mm for o in objs]),
                           np.array([0.5 * max(o.extent_mm) for o in objs]),
                           self._saliency(frameset, ctx.rig, objs, ctx.extras.get("saliency_map")), prior_p)
            em = self.error_models
            model = em.for_child(ctx.child_code) if em is not None else self.model
            ray = em.at_camera_yaw(ctx.gaze, ctx.rig) if em is not None and ctx.gaze is not None else ctx.gaze
            est = posterior(ray, ts, model=model, t_ns=ctx.gaze.t_ns if ctx.gaze is not None else t_ns)
            ctx.extras["attention_reason"] = "ok" if est.map_target != ELSEWHERE else "elsewhere"
            if self.saccades is not None and self.saccades.in_saccade(ctx.gaze):
                est = AttentionEstimate(est.t_ns, {ELSEWHERE: 1.0}, ELSEWHERE, 1.0, est.sensor_id, est.gaze_confidence)
                ctx.extras["attention_reason"] = "saccade"
            pts = ctx.extras.get("map_points_mm")
            labels = None
            prep = ctx.extras.get("map_labels")  # prepared in the mapping thread (prepared.py)
            if isinstance(pts, np.ndarray) and pts.size:
                if (isinstance(prep, tuple) and prep[0] is pts and prep[3] == _boxes_key(objs)
                        and prep[4] == self.table_margin_mm):
                    pts, labels = prep[1], prep[2]
                else:
                    pts = self._above_table(pts, ctx.rig)
            if isinstance(pts, np.ndarray) and pts.size and ctx.gaze is not None and est.map_target != ELSEWHERE:
                if labels is None:
                    labels = self._point_labels(pts, objs)
                sh, _ = model.sigma_deg(ray.head_yaw_deg)
                w = attended_points(
                    pts, np.asarray(ctx.gaze.origin_mm), np.asarray(ctx.gaze.direction),
                    epsilon_deg=self.epsilon_deg, theta_deg=self.theta_deg, sigma_deg=float(sh),
                    gap_mm=2.0 * self.map_voxel_mm, labels=labels)
                ctx.extras["attention_points_mm"] = pts  # the points ``map_weights`` belong to
                ctx.extras["map_weights"] = w
                hit = np.flatnonzero(w)  # points outside the cone or hidden add nothing to any mass
                ctx.extras["attention_mass"] = object_mass(pts[hit], w[hit], objs)
                if self.heatmap_sensor is not None:
                    ctx.extras["attention_heatmap"] = self._heatmap(frameset, ctx.rig, pts, w, labels)
        except Exception as exc:  # noqa: BLE001 - the issue: bad input gives "elsewhere", never an exception
            self.errors += 1
            if self.errors == 1 or self.errors % 100 == 0:
                logger.warning("attention: elsewhere after %s error(s), last: %r", self.errors, exc)
            ctx.extras["attention_reason"] = str(exc)
            g = ctx.gaze
            est = AttentionEstimate(t_ns, {ELSEWHERE: 1.0}, ELSEWHERE, 1.0, g.sensor_id if g else "", 0.0)
        ctx.attention = est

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
        self.confirmed: list[str] = []

    def _confirm(self, target_id: str) -> None:
        obj = self._objects.get(target_id)
        self.confirmed.append(target_id)
        if obj is not None and obj.kind == "object":
            # the rest of the table makes the prior's fit a choice model (selection bias)
            others = [(o.mean_uv, o.size_mm) for o in self._objects.values()
                      if o.kind == "object" and o.object_id != target_id]
            self.priors.learn(self._child, obj.mean_uv, obj.size_mm, others=others)

    def process(self, frameset: FrameSet, ctx: FrameContext) -> None:
        self._objects = {o.object_id: o for o in ctx.objects}
        self._child = ctx.child_code
        cues, markers = self.inbox.drain()
        for c in cues:
            self.tracker.on_cue(c)
        for m in markers:
            self.tracker.on_marker(m)
        valid = ctx.attention is not None and ctx.attention.gaze_confidence > 0
        ctx.episodes = self.tracker.update(ctx.attention, frameset.t_ref_ns, self._objects, valid=valid)

    def close(self) -> None:
        pass
