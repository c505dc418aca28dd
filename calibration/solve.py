"""The whole solve from board views: webcam intrinsics, pose-graph chaining, joint refinement,
and the rig file that comes out (core's format, with RMS, date and software version).
"""

from __future__ import annotations

import datetime as _dt
import logging
from dataclasses import dataclass, field, replace
from importlib import metadata

import cv2
import numpy as np

from gazetable.calibration.board import BoardSpec
from gazetable.calibration.bundle import BundleResult, bundle_adjust
from gazetable.calibration.detect import BoardView
from gazetable.calibration.errors import CalibrationError
from gazetable.calibration.intrinsics import IntrinsicsResult, calibrate_intrinsics
from gazetable.calibration.plan import ALIGN_SIGMA_DEG, TABLE_VIEW_PREFIX
from gazetable.calibration.posegraph import ANCHOR_VIEW, initial_poses
from gazetable.calibration.stills import camera_at_size
from gazetable.core.camera import CameraModel
from gazetable.core.geometry import Pose
from gazetable.core.rig import Rig, SensorSpec, Target

logger = logging.getLogger(__name__)


def software_version() -> str:
    try:
        return f"gazetable {metadata.version('gazetable')}"
    except metadata.PackageNotFoundError:  # running from a bare checkout
        return "gazetable unknown"


@dataclass(slots=True)
class RigSolution:
    """Everything the extrinsics step found, before and after joint refinement."""

    intrinsics: dict[str, IntrinsicsResult]
    cameras_initial: dict[str, CameraModel]
    T_table_sensor_initial: dict[str, Pose]
    T_table_board_initial: dict[str, Pose]
    bundle: BundleResult
    notes: list[str] = field(default_factory=list)


def solve_rig(views: list[BoardView], *, spec: BoardSpec, device_cameras: dict[str, CameraModel],
              webcam_sizes: dict[str, tuple[int, int]], guesses: dict[str, CameraModel] | None = None,
              refine_device_intrinsics: bool = False, anchor: str = ANCHOR_VIEW,
              table_depth_mm: dict[str, np.ndarray] | None = None, max_plane_points: int = 3000,
              seed: int = 0, lens_model: str = "radial",
              aligned_views: set[str] | None = None,
              use_table_edges: bool = True) -> RigSolution:
    """Calibrate webcams' lenses, chain all sensors from the anchor, then bundle-adjust.

    Args:
        device_cameras: lenses read from depth units' stored calibration (fixed unless
            ``refine_device_intrinsics``), at the size of their views (stills: ``camera_at_size``).
        webcam_sizes: (width, height) of each webcam whose lens is fitted from its views.
        table_depth_mm: per depth unit, an aligned depth image (uint16 mm) of the bare table top
            (the anchor view's, at the stream's size or any size of the same aspect), which fixes
            the table plane in the joint refinement.
        lens_model: what a fitted lens may vary ("radial" or "full", see bundle.LENS_MODELS).
        aligned_views: table placements laid parallel to the anchor (default: the plan's
            ``table_NN`` views), tied to it by a prior in the joint refinement.
        use_table_edges: the table top's edges in ``table_depth_mm`` (``table_edge_direction``)
            hold the table frame's yaw like one more board laid parallel to them.
    """
    overlap = set(device_cameras) & set(webcam_sizes)
    if overlap:
        raise CalibrationError(f"sensor(s) {sorted(overlap)} listed both as depth unit and webcam",
                               todo="fix the sensors' roles in the config")
    guesses = guesses or {}
    intr: dict[str, IntrinsicsResult] = {}
    for sid, size in sorted(webcam_sizes.items()):
        own = [v for v in views if v.sensor_id == sid]
        intr[sid] = calibrate_intrinsics(own, spec=spec, sensor_id=sid, image_size=size, guess=guesses.get(sid),
                                        lens_model=lens_model)
    cameras = {**device_cameras, **{s: r.camera for s, r in intr.items()}}
    for sid in cameras:
        if not any(v.sensor_id == sid for v in views):
            raise CalibrationError("no board found in any view", sensor=sid,
                                   todo="check the sensor is connected and the board is in its view")
    T_s0, T_b0 = initial_poses(views, cameras, spec, anchor=anchor)
    aligned = aligned_views if aligned_views is not None else \
        {v.view_id for v in views if v.view_id.startswith(TABLE_VIEW_PREFIX)}
    refine = set(webcam_sizes) | (set(device_cameras) if refine_device_intrinsics else set())
    rng = np.random.default_rng(seed)
    plane: dict[str, np.ndarray] = {}
    depth_cam: dict[str, CameraModel] = {}
    for sid, depth in (table_depth_mm or {}).items():
        if sid not in cameras:
            continue
        # Depth comes at the stream's size, the colour views may be stills: the lens at the depth's size.
        depth_cam[sid] = camera_at_size(cameras[sid], (depth.shape[1], depth.shape[0]), sensor_id=sid)
        pts, _ = depth_cam[sid].backproject_depth(depth)
        if pts.shape[0] < 100:
            raise CalibrationError(f"only {pts.shape[0]} valid depth pixels on the table", sensor=sid,
                                   todo="clear the table, light it, and check the depth stream is enabled")
        plane[sid] = pts[rng.choice(pts.shape[0], size=min(max_plane_points, pts.shape[0]), replace=False)]
    edges: dict[str, np.ndarray] = {}
    notes: list[str] = []
    for sid, depth in (table_depth_mm or {}).items() if use_table_edges else ():
        d = table_edge_direction(depth, depth_cam[sid]) if sid in depth_cam else None
        if d is None:
            continue
        off = _axis_offset_deg(T_s0[sid].R @ d)
        if off > MAX_EDGE_OFFSET_DEG:  # not the table's rim (a cluttered or partly seen table): keep the anchor's yaw
            notes.append(f"{sid}: table edges {off:.1f} deg off the anchor's axes; edges not used")
            logger.warning("%s", notes[-1])
            continue
        edges[sid] = d
    ba = bundle_adjust(views, cameras, spec, T_table_sensor=T_s0, T_table_board=T_b0, refine_intrinsics=refine,
                       anchor=anchor, table_points_mm=plane, lens_model=lens_model,
                       aligned_views=aligned, align_sigma_deg=1.5 * ALIGN_SIGMA_DEG,
                       table_edges=edges)
    return RigSolution(intr, cameras, T_s0, T_b0, ba, notes)


MAX_EDGE_OFFSET_DEG = 3.0  # an anchor laid along a ruler is far closer; beyond this the "edge" is something else


def _axis_offset_deg(d_table: np.ndarray) -> float:
    """Angle (deg) between a direction's horizontal part and the nearest of the table's x and y axes."""
    a = float(np.degrees(np.arctan2(d_table[1], d_table[0]))) % 90.0
    return min(a, 90.0 - a)


def table_edge_direction(depth_mm: np.ndarray, camera: CameraModel, *, plane_tol_mm: float = 30.0,
                         min_side_points: int = 40) -> np.ndarray | None:
    """Direction (unit, sensor frame) of the table top's edges in a depth unit's view of the bare table.

    The table top is the largest set of depth pixels within ``plane_tol_mm`` of its robust plane;
    its outline (contour pixels off the image border, rays cut with the plane, so no depth noise)
    is split into the sides of its minimum-area rectangle and a line is fitted to each side. The
    sides' angles modulo 90 deg, weighted by length, give one direction of the table's edge grid
    (None when fewer than one side is fully seen). The anchor is laid parallel to these edges.
    """
    pts, vu = camera.backproject_depth(depth_mm)
    if pts.shape[0] < 500:
        return None
    c = np.median(pts, axis=0)
    sub = pts[:: max(1, pts.shape[0] // 5000)]
    normal = np.linalg.svd(sub - c, full_matrices=False)[2][2]
    top = np.abs((pts - c) @ normal) < plane_tol_mm
    c = np.median(pts[top], axis=0)
    basis = np.linalg.svd(pts[top][:: max(1, int(top.sum()) // 5000)] - c, full_matrices=False)[2]
    e1, e2, normal = basis[0], basis[1], basis[2]
    mask = np.zeros(depth_mm.shape[:2], np.uint8)
    mask[vu[top, 0], vu[top, 1]] = 255
    mask = cv2.morphologyEx(mask, cv2.MORPH_OPEN, np.ones((3, 3), np.uint8))
    contours, _ = cv2.findContours(mask, cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_NONE)
    if not contours:
        return None
    cont = max(contours, key=cv2.contourArea).reshape(-1, 2).astype(np.float64)
    h, w = depth_mm.shape[:2]
    inside = (cont[:, 0] > 2) & (cont[:, 0] < w - 3) & (cont[:, 1] > 2) & (cont[:, 1] < h - 3)
    rays = np.concatenate([camera.undistort_px(cont), np.ones((cont.shape[0], 1))], axis=1)
    on_plane = rays * ((normal @ c) / (rays @ normal))[:, None]
    q = np.stack([(on_plane - c) @ e1, (on_plane - c) @ e2], axis=1).astype(np.float32)
    box = cv2.boxPoints(cv2.minAreaRect(q))
    angles, weights = [], []
    for k in range(4):
        a, b = box[k], box[(k + 1) % 4]
        u = (b - a) / max(float(np.linalg.norm(b - a)), 1e-6)
        dist = np.abs((q - a) @ np.array([-u[1], u[0]]))
        side = inside & (dist < 25.0)
        if side.sum() < min_side_points:
            continue
        vx, vy, _, _ = cv2.fitLine(q[side], cv2.DIST_HUBER, 0, 0.01, 0.01).ravel()
        angles.append(np.arctan2(vy, vx) % (np.pi / 2))
        weights.append(float(side.sum()))
    if not angles:
        return None
    # Mean of angles modulo 90 deg: average on the circle of 4 x angle.
    ang = float(np.angle(np.sum(np.asarray(weights) * np.exp(4j * np.asarray(angles))))) / 4.0
    d = np.cos(ang) * e1 + np.sin(ang) * e2
    return d / np.linalg.norm(d)


def rig_from_solution(base: Rig, sol: RigSolution, *, targets: dict[str, Target] | None = None,
                      date: str | None = None) -> Rig:
    """A new rig: ``base``'s sensors (ids, models, roles) with the solved lenses and poses.

    Lenses solved at another size (the depth units' stills) are scaled to ``base``'s stream size.

    Raises:
        CalibrationError: a sensor of ``base`` has no solution (the daemon would refuse the rig).
    """
    day = date or _dt.date.today().isoformat()
    missing = [s for s in base.sensors if s not in sol.bundle.T_table_sensor]
    if missing:
        raise CalibrationError(f"no calibration for configured sensor(s) {missing}",
                               todo="run the extrinsics step with views from those sensors")
    sensors = {}
    for sid, spec in base.sensors.items():
        # Solved at the views' size (stills for the depth units); the rig keeps the stream's lens and
        # its RMS in the stream's pixels.
        cam = sol.bundle.cameras[sid]
        stream = camera_at_size(cam, (spec.camera.width, spec.camera.height), sensor_id=sid)
        rms = float(sol.bundle.rms_after_px[sid]) * stream.width / cam.width
        sensors[sid] = replace(spec, camera=stream, T_table_sensor=sol.bundle.T_table_sensor[sid],
                               rms_px=round(rms, 4), date=day)
    return replace(base, sensors=sensors, targets=dict(targets if targets is not None else base.targets),
                   date=day, software=software_version())


def pose_errors(est: dict[str, Pose], truth: dict[str, Pose]) -> dict[str, tuple[float, float]]:
    """Per sensor (position error mm, rotation error deg) of estimated vs true ``T_table_sensor``."""
    from gazetable.core.geometry import rotation_angle_deg
    return {s: (float(np.linalg.norm(est[s].t - truth[s].t)), rotation_angle_deg(est[s].R, truth[s].R))
            for s in est if s in truth}
