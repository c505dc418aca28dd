"""The whole solve from board views: webcam intrinsics, pose-graph chaining, joint refinement,
and the rig file that comes out (core's format, with RMS, date and software version).
"""

from __future__ import annotations

import datetime as _dt
import logging
from dataclasses import dataclass, field, replace
from importlib import metadata

import numpy as np

from gazetable.calibration.board import BoardSpec
from gazetable.calibration.bundle import BundleResult, bundle_adjust
from gazetable.calibration.detect import BoardView
from gazetable.calibration.errors import CalibrationError
from gazetable.calibration.intrinsics import IntrinsicsResult, calibrate_intrinsics
from gazetable.calibration.plan import ALIGN_SIGMA_DEG, TABLE_VIEW_PREFIX
from gazetable.calibration.posegraph import ANCHOR_VIEW, initial_poses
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
              aligned_views: set[str] | None = None) -> RigSolution:
    """Calibrate webcams' lenses, chain all sensors from the anchor, then bundle-adjust.

    Args:
        device_cameras: lenses read from depth units' stored calibration (fixed unless
            ``refine_device_intrinsics``).
        webcam_sizes: (width, height) of each webcam whose lens is fitted from its views.
        table_depth_mm: per depth unit, an aligned depth image (uint16 mm) of the bare table top
            (the anchor view's), which fixes the table plane in the joint refinement.
        lens_model: what a fitted lens may vary ("radial" or "full", see bundle.LENS_MODELS).
        aligned_views: table placements laid parallel to the anchor (default: the plan's
            ``table_NN`` views), tied to it by a prior in the joint refinement.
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
    for sid, depth in (table_depth_mm or {}).items():
        if sid not in cameras:
            continue
        pts, _ = cameras[sid].backproject_depth(depth)
        if pts.shape[0] < 100:
            raise CalibrationError(f"only {pts.shape[0]} valid depth pixels on the table", sensor=sid,
                                   todo="clear the table, light it, and check the depth stream is enabled")
        plane[sid] = pts[rng.choice(pts.shape[0], size=min(max_plane_points, pts.shape[0]), replace=False)]
    ba = bundle_adjust(views, cameras, spec, T_table_sensor=T_s0, T_table_board=T_b0, refine_intrinsics=refine,
                       anchor=anchor, table_points_mm=plane, lens_model=lens_model,
                       aligned_views=aligned, align_sigma_deg=1.5 * ALIGN_SIGMA_DEG)
    return RigSolution(intr, cameras, T_s0, T_b0, ba)


def rig_from_solution(base: Rig, sol: RigSolution, *, targets: dict[str, Target] | None = None,
                      date: str | None = None) -> Rig:
    """A new rig: ``base``'s sensors (ids, models, roles) with the solved lenses and poses.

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
        sensors[sid] = replace(spec, camera=sol.bundle.cameras[sid], T_table_sensor=sol.bundle.T_table_sensor[sid],
                               rms_px=round(float(sol.bundle.rms_after_px[sid]), 4), date=day)
    return replace(base, sensors=sensors, targets=dict(targets if targets is not None else base.targets),
                   date=day, software=software_version())


def pose_errors(est: dict[str, Pose], truth: dict[str, Pose]) -> dict[str, tuple[float, float]]:
    """Per sensor (position error mm, rotation error deg) of estimated vs true ``T_table_sensor``."""
    from gazetable.core.geometry import rotation_angle_deg
    return {s: (float(np.linalg.norm(est[s].t - truth[s].t)), rotation_angle_deg(est[s].R, truth[s].R))
            for s in est if s in truth}
