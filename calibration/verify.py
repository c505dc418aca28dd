"""Verification: per-sensor reprojection RMS, cross-sensor consistency (mm), depth-plane error,
a pass/warn/fail verdict with the reason and what to do, and a top-view PNG of the rig.

Depth-plane check: the board's plane in the sensor frame comes from its PnP pose; depth pixels
inside the board's detected corner hull are back-projected and their distances to that plane
summarised. A systematic offset means a depth scale/offset problem or a wrong pose; a large
spread, noisy depth (too far, too dark, reflective print).
"""

from __future__ import annotations

import logging
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable, Literal

import cv2
import numpy as np

from gazetable.calibration.board import BoardSpec, corner_points_mm
from gazetable.calibration.bundle import BundleResult
from gazetable.calibration.detect import BoardView
from gazetable.calibration.errors import CalibrationError
from gazetable.calibration.posegraph import board_pose_pnp
from gazetable.calibration.stills import camera_at_size, rescale_view
from gazetable.core.camera import CameraModel
from gazetable.core.geometry import Pose
from gazetable.core.rig import Rig

logger = logging.getLogger(__name__)

Verdict = Literal["pass", "warn", "fail"]
RMS_PX = (1.0, 2.0)          # pass below the first, warn below the second
CONSISTENCY_MM = (5.0, 15.0)
DEPTH_MM = (10.0, 25.0)
MIN_VALID_FRACTION = 0.2


@dataclass(frozen=True, slots=True)
class DepthPlaneResult:
    sensor_id: str
    view_id: str
    n_points: int
    valid_fraction: float
    median_mm: float   # signed: + means depth behind the board plane
    rms_mm: float
    p95_abs_mm: float


def depth_plane_error(depth_mm: np.ndarray, view: BoardView, camera: CameraModel, T_sensor_board: Pose) -> DepthPlaneResult:
    """Distances (mm) of the depth points on the board to the board plane, for one view.

    Raises:
        CalibrationError: the depth image has the wrong shape/type, or too little valid depth on the board.
    """
    sid = view.sensor_id
    if depth_mm.ndim != 2 or depth_mm.dtype != np.uint16:
        raise CalibrationError(f"depth image must be 2-D uint16 mm, got {depth_mm.shape} {depth_mm.dtype}",
                               sensor=sid, todo="record the aligned depth stream (uint16, mm)")
    if depth_mm.shape != (camera.height, camera.width):
        raise CalibrationError(f"depth {depth_mm.shape[1]}x{depth_mm.shape[0]} does not match the colour lens "
                               f"{camera.width}x{camera.height}", sensor=sid,
                               todo="align depth to the colour stream (depthai setDepthAlign) before calibrating")
    mask = np.zeros(depth_mm.shape, np.uint8)
    hull = cv2.convexHull(view.corners_px.astype(np.float32)).astype(np.int32)
    cv2.fillConvexPoly(mask, hull, 1)
    region = mask > 0
    n_region = int(region.sum())
    masked = np.where(region, depth_mm, 0).astype(np.uint16)
    pts, _ = camera.backproject_depth(masked)
    frac = pts.shape[0] / max(n_region, 1)
    if n_region == 0 or frac < MIN_VALID_FRACTION:
        raise CalibrationError(f"view {view.view_id}: only {100 * frac:.0f}% of the board has valid depth",
                               sensor=sid, todo="bring the board within the depth unit's range (0.3-3 m), light it "
                                                "evenly, avoid glossy prints, and check the depth stream is enabled")
    n = T_sensor_board.R[:, 2]
    d = (pts - T_sensor_board.t) @ n  # board z points away from the camera: + = behind the plane
    res = DepthPlaneResult(sid, view.view_id, int(pts.shape[0]), float(frac), float(np.median(d)),
                           float(np.sqrt(np.mean(d ** 2))), float(np.percentile(np.abs(d), 95)))
    logger.info("%s/%s depth plane: median %.1f mm rms %.1f mm (%d points)", sid, view.view_id,
                res.median_mm, res.rms_mm, res.n_points)
    return res


@dataclass(slots=True)
class SensorCheck:
    sensor_id: str
    verdict: Verdict
    rms_px: float
    consistency_mm: float | None  # worst median corner disagreement with another sensor
    depth_mm: float | None        # worst |median| depth-plane error
    reasons: list[str] = field(default_factory=list)
    todo: list[str] = field(default_factory=list)


def _grade(value: float | None, limits: tuple[float, float]) -> Verdict:
    if value is None or value <= limits[0]:
        return "pass"
    return "warn" if value <= limits[1] else "fail"


def cross_sensor_consistency(views: list[BoardView], bundle: BundleResult, spec: BoardSpec) -> dict[tuple[str, str], float]:
    """Median distance (mm) in the table frame between the same corners seen by two sensors.

    Each sensor's board pose comes from its own PnP (refined lens), mapped through its own
    refined ``T_table_sensor``: where sensors disagree, so do these corners.
    """
    obj = corner_points_mm(spec)
    by_view: dict[str, dict[str, np.ndarray]] = {}
    for v in views:
        if v.sensor_id not in bundle.T_table_sensor:
            continue
        T_sb, _ = board_pose_pnp(v, bundle.cameras[v.sensor_id], spec)
        by_view.setdefault(v.view_id, {})[v.sensor_id] = (bundle.T_table_sensor[v.sensor_id] @ T_sb).apply(obj)
    pairs: dict[tuple[str, str], list[float]] = {}
    for sensors in by_view.values():
        ids = sorted(sensors)
        for i, a in enumerate(ids):
            for b in ids[i + 1:]:
                pairs.setdefault((a, b), []).append(float(np.median(np.linalg.norm(sensors[a] - sensors[b], axis=1))))
    return {k: float(np.median(v)) for k, v in pairs.items()}


def verify(views: list[BoardView], bundle: BundleResult, spec: BoardSpec, *,
           depth: list[DepthPlaneResult] | None = None) -> list[SensorCheck]:
    """A verdict per sensor, with reasons and what to do for every warn/fail."""
    cons = cross_sensor_consistency(views, bundle, spec)
    out = []
    for sid in sorted(bundle.T_table_sensor):
        rms = bundle.rms_after_px[sid]
        mine = [v for (a, b), v in cons.items() if sid in (a, b)]
        c = max(mine) if mine else None
        dd = [abs(d.median_mm) for d in (depth or []) if d.sensor_id == sid]
        dm = max(dd) if dd else None
        chk = SensorCheck(sid, "pass", rms, c, dm)
        grades = {"rms": _grade(rms, RMS_PX), "consistency": _grade(c, CONSISTENCY_MM), "depth": _grade(dm, DEPTH_MM)}
        if grades["rms"] != "pass":
            chk.reasons.append(f"reprojection RMS {rms:.2f} px (pass <= {RMS_PX[0]})")
            chk.todo.append("recapture sharper views (steady board, good light); check the lens focus is fixed")
        if grades["consistency"] != "pass":
            chk.reasons.append(f"disagrees with another sensor by {c:.1f} mm (pass <= {CONSISTENCY_MM[0]})")
            chk.todo.append("capture more views seen by this sensor and its neighbours together; check it did "
                            "not move during calibration")
        if grades["depth"] != "pass":
            chk.reasons.append(f"depth off the board plane by {dm:.1f} mm (pass <= {DEPTH_MM[0]})")
            chk.todo.append("check the depth unit's stored calibration and depth alignment to colour")
        if mine == [] and len(bundle.T_table_sensor) > 1:
            chk.reasons.append("shares no view with another sensor: consistency not checked")
            grades["shared"] = "warn"
            chk.todo.append("capture a view this sensor and another sensor see together")
        order = {"pass": 0, "warn": 1, "fail": 2}
        chk.verdict = max(grades.values(), key=lambda g: order[g])  # type: ignore[assignment]
        out.append(chk)
    return out


def plot_top_view(rig: Rig, path: str | Path, *, title: str = "") -> Path:
    """A PNG of the rig seen from above: table, sensors with their viewing directions, targets."""
    import matplotlib
    matplotlib.use("Agg")
    from matplotlib.figure import Figure
    from matplotlib.patches import Rectangle

    fig = Figure(figsize=(7, 5.5), dpi=110)
    ax = fig.add_subplot(1, 1, 1)
    w, h = rig.table_size_mm
    ax.add_patch(Rectangle((-w / 2, -h / 2), w, h, fill=False, lw=1.5, label="table"))
    colours = {"face_cam": "tab:blue", "child_depth": "tab:green", "table_depth": "tab:orange"}
    for sid, s in rig.sensors.items():
        p, z = s.T_table_sensor.t, s.T_table_sensor.R[:, 2]
        ax.plot(p[0], p[1], "o", color=colours.get(s.role, "k"))
        ax.arrow(p[0], p[1], 150 * z[0], 150 * z[1], head_width=20, color=colours.get(s.role, "k"))
        ax.annotate(f"{sid}\nz={p[2]:.0f}", (p[0], p[1]), fontsize=7, xytext=(5, 5), textcoords="offset points")
    for tid, t in rig.targets.items():
        ax.plot(t.position_mm[0], t.position_mm[1], "s", color="tab:red")
        ax.annotate(tid, (t.position_mm[0], t.position_mm[1]), fontsize=7, xytext=(5, -10), textcoords="offset points")
    ax.plot(rig.child_eye_mm[0], rig.child_eye_mm[1], "*", color="tab:purple", ms=12)
    ax.annotate("child eye", (rig.child_eye_mm[0], rig.child_eye_mm[1]), fontsize=7, xytext=(5, 5),
                textcoords="offset points")
    ax.set_aspect("equal")
    ax.set_xlabel("x (mm, toward the robot)")
    ax.set_ylabel("y (mm, child's left)")
    ax.set_title(title or f"rig {rig.name} ({rig.date})", fontsize=9)
    ax.grid(alpha=0.3)
    out = Path(path)
    out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out)
    logger.info("top view written to %s", out)
    return out


def bundle_from_rig(rig: Rig) -> BundleResult:
    """A solved rig file as a :class:`BundleResult` (no board poses), to verify it after the fact."""
    rms = {sid: s.rms_px for sid, s in rig.sensors.items()}
    return BundleResult({sid: s.T_table_sensor for sid, s in rig.sensors.items()}, {},
                        {sid: s.camera for sid, s in rig.sensors.items()}, rms, dict(rms), {sid: 0 for sid in rig.sensors})


def checks_summary(checks: list[SensorCheck]) -> dict[str, dict[str, object]]:
    """JSON-ready verdicts per sensor (the wizard's report)."""
    return {c.sensor_id: {"verdict": c.verdict, "rms_px": c.rms_px, "consistency_mm": c.consistency_mm,
                          "depth_mm": c.depth_mm, "reasons": c.reasons, "todo": c.todo} for c in checks}


def depth_checks(views: list[BoardView], rig: Rig, spec: BoardSpec, *,
                 depth_for: Callable[[str, str], np.ndarray | None]) -> list[DepthPlaneResult]:
    """Depth-plane errors of every depth unit's board view that has a recorded depth image."""
    out = []
    for v in views:
        s = rig.sensors.get(v.sensor_id)
        if s is None or not s.has_depth or v.view_id in ("robot", "therapist"):
            continue
        d = depth_for(v.sensor_id, v.view_id)
        if d is not None:
            # The colour view may be a still; depth comes at the stream's size: pose from the view's
            # pixels, the board's hull in the depth's.
            T_sb, _ = board_pose_pnp(v, camera_at_size(s.camera, v.image_size, sensor_id=v.sensor_id), spec)
            size = (d.shape[1], d.shape[0]) if d.ndim == 2 else v.image_size
            out.append(depth_plane_error(d, rescale_view(v, size),
                                         camera_at_size(s.camera, size, sensor_id=v.sensor_id), T_sb))
    return out
