"""The capture plan: where the operator puts the board, in words and as nominal poses.

Three kinds of placement: the anchor (flat at the table centre: it defines the table frame),
more flat placements on the table (overhead depth unit), and the board held at the child's seat
facing the face cameras at varied tilts; tilting it back (face up) lets the overhead unit see it
too, which links the two groups. The twin renders exactly these poses; on real hardware the
wizard shows the description and takes whatever pose the operator achieved.

Targets: the operator holds the board flat against the robot's face (printed side toward the
child) and at the therapist's seat; any calibrated sensor that sees it places that target in the
table frame. The robot head's centre is the board centre pushed ``head_depth_mm`` behind it.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass

import numpy as np

from gazetable.calibration.board import BoardSpec
from gazetable.calibration.bundle import BundleResult
from gazetable.calibration.detect import BoardView
from gazetable.calibration.errors import CalibrationError
from gazetable.calibration.posegraph import ANCHOR_VIEW, T_table_board_anchor, board_pose_pnp
from gazetable.core.camera import CameraModel
from gazetable.core.geometry import Pose, rotation_about
from gazetable.core.rig import Rig, Target

logger = logging.getLogger(__name__)

TABLE_VIEW_PREFIX = "table_"  # flat placements laid parallel to the anchor (bundle_adjust's aligned_views)
ALIGN_SIGMA_DEG = 0.1  # how well an operator lays a board parallel to the table's edges along a ruler


@dataclass(frozen=True, slots=True)
class Placement:
    """One board placement: its id, what to tell the operator, its nominal ``T_table_board``."""

    view_id: str
    kind: str  # "anchor", "table", "seat"
    instruction: str
    T_table_board: Pose


def seat_pose(spec: BoardSpec, *, centre_mm: np.ndarray, tilt_back_deg: float, yaw_deg: float,
              roll_deg: float = 0.0) -> Pose:
    """Board held upright at ``centre_mm`` facing +x (the cameras), tilted back / turned / rolled."""
    # Upright facing +x: board x = table +y (camera right), y = -z (down the page), z = -x.
    R0 = np.stack([np.array([0.0, 1.0, 0.0]), np.array([0.0, 0.0, -1.0]), np.array([-1.0, 0.0, 0.0])], axis=1)
    R = rotation_about(np.array([0.0, 0.0, 1.0]), yaw_deg) @ rotation_about(np.array([0.0, 1.0, 0.0]), -tilt_back_deg) \
        @ R0 @ rotation_about(np.array([0.0, 0.0, 1.0]), roll_deg)
    centre_b = np.array([spec.width_mm / 2.0, spec.height_mm / 2.0, 0.0])
    return Pose(R, np.asarray(centre_mm, dtype=float) - R @ centre_b)


def table_pose(spec: BoardSpec, *, centre_mm: np.ndarray, yaw_deg: float, tilt_deg: float = 0.0) -> Pose:
    """Board lying printed side up at ``centre_mm`` on the table, turned ``yaw_deg``, propped ``tilt_deg``."""
    A = T_table_board_anchor(spec)
    R = rotation_about(np.array([0.0, 0.0, 1.0]), yaw_deg) @ rotation_about(np.array([0.0, 1.0, 0.0]), tilt_deg) @ A.R
    centre_b = np.array([spec.width_mm / 2.0, spec.height_mm / 2.0, 0.0])
    return Pose(R, np.asarray(centre_mm, dtype=float) - R @ centre_b)


# Image cells (fractions of width, height) an aimed view centres the board on, in an order that
# spreads consecutive views; corners and edges pin the principal point and distortion.
AIM_CELLS = ((0.25, 0.25), (0.75, 0.75), (0.75, 0.25), (0.25, 0.75), (0.5, 0.5), (0.5, 0.2), (0.2, 0.5),
             (0.8, 0.5), (0.5, 0.8))


def aimed_pose(spec: BoardSpec, *, camera: CameraModel, T_table_cam: Pose, cell: tuple[float, float],
               distance_mm: float, tilt_deg: float, tilt_axis_deg: float, roll_deg: float) -> Pose:
    """``T_table_board`` of the board centred on image ``cell`` of a camera, facing it, tilted.

    What the coverage guide asks of the operator ("cover the top-left of camera X's image, tilted").
    """
    d = np.array([(cell[0] * camera.width - camera.cx) / camera.fx,
                  (cell[1] * camera.height - camera.cy) / camera.fy, 1.0])
    d /= np.linalg.norm(d)
    x = np.array([1.0, 0.0, 0.0]) - d[0] * d
    x /= np.linalg.norm(x)
    R0 = np.stack([x, np.cross(d, x), d], axis=1)  # board z along the ray: printed side to the camera
    phi = np.radians(tilt_axis_deg)
    axis = np.cos(phi) * R0[:, 0] + np.sin(phi) * R0[:, 1]
    R = rotation_about(axis, tilt_deg) @ R0 @ rotation_about(np.array([0.0, 0.0, 1.0]), roll_deg)
    centre_b = np.array([spec.width_mm / 2.0, spec.height_mm / 2.0, 0.0])
    return T_table_cam @ Pose(R, d * distance_mm - R @ centre_b)


def aim_from_rig(rig: Rig) -> dict[str, tuple[CameraModel, Pose]]:
    """The face cameras' nominal lenses and poses (the rig template's), for ``capture_plan(aim=)``."""
    return {sid: (s.camera, s.T_table_sensor) for sid, s in rig.sensors.items() if s.role == "face_cam"}


# Heights (mm, from the child's eye) of the link views, cycled: the spread of the link corners'
# heights is what fixes the seat group's tilt to the overhead unit (which looks down on them),
# so they alternate low and high within the face cameras' and depth unit 1's view (z ~ 150-350 mm).
LINK_HEIGHTS_MM = (-120.0, 20.0, -60.0, -170.0, 50.0)


def link_pose(spec: BoardSpec, *, eye_mm: np.ndarray, k: int, rng: np.random.Generator) -> Pose:
    """The ``k``-th link view: held at the seat tilted back 35-55 deg (face up), turned to a face camera.

    Tilted back, the board faces the overhead unit enough for all its corners while the face
    cameras and depth unit 1 still see it; consecutive link views change height and turn.
    """
    dz = LINK_HEIGHTS_MM[k % len(LINK_HEIGHTS_MM)] + float(rng.uniform(-25, 25))
    c = eye_mm + np.array([rng.uniform(160, 280), rng.uniform(-130, 130), dz])
    yaw = (-25.0, 0.0, 25.0)[k % 3] + float(rng.uniform(-8, 8))
    return seat_pose(spec, centre_mm=c, tilt_back_deg=float(rng.uniform(35, 55)), yaw_deg=yaw,
                     roll_deg=float(rng.uniform(-15, 15)))


def capture_plan(spec: BoardSpec, *, child_eye_mm: np.ndarray, n_seat: int = 14, n_table: int = 5,
                 seed: int = 0, aim: dict[str, tuple[CameraModel, Pose]] | None = None,
                 link_every: int = 2) -> list[Placement]:
    """The default plan: the anchor, ``n_table`` table placements and ``n_seat`` seat placements.

    Every ``link_every``-th seat placement is a link view (``link_pose``: tilted back so the
    overhead unit sees it too, at alternating heights); it ties the seat group (face cameras,
    depth unit 1) to the table frame. The others face the cameras at varied tilts and turns so
    the lenses are observable. With ``aim`` (face camera id -> nominal lens and ``T_table_sensor``,
    e.g. the rig template's) those are instead aimed at each camera in turn, centred on a
    different image cell each time, so every lens gets corners over its whole image.
    """
    if link_every < 2:
        raise ValueError(f"capture_plan: link_every {link_every} must be >= 2 (some views must face the cameras)")
    aimed = sorted(aim or {})
    rng = np.random.default_rng(seed)
    eye = np.asarray(child_eye_mm, dtype=float)
    plan = [Placement(ANCHOR_VIEW, "anchor", "lay the board flat at the table centre, printed side up, "
                      "its first row toward the child", T_table_board_anchor(spec))]
    for k in range(n_table):
        # Laid like the anchor (edges parallel to the table's, against a ruler) but shifted toward
        # the table's quadrants in turn: the spread boards pin the table frame's yaw (bundle prior).
        qx, qy = (1, 1, -1, -1)[k % 4], (1, -1, -1, 1)[k % 4]
        c = np.array([qx * rng.uniform(170, 300), qy * rng.uniform(100, 200), 0.0])
        yaw = float(rng.normal(0.0, ALIGN_SIGMA_DEG))  # the operator's alignment error
        plan.append(Placement(f"{TABLE_VIEW_PREFIX}{k:02d}", "table",
                              f"lay the board flat on the table near ({c[0]:.0f}, {c[1]:.0f}) mm, its edges "
                              "parallel to the table's edges like the first one (push it along a ruler)",
                              table_pose(spec, centre_mm=c, yaw_deg=yaw)))
    n_link = n_aimed = 0
    for k in range(n_seat):
        if k % link_every == link_every - 1:
            height = "low" if LINK_HEIGHTS_MM[n_link % len(LINK_HEIGHTS_MM)] < -90 else "high"
            plan.append(Placement(f"seat_{k:02d}", "seat",
                                  f"hold the board at the child's seat, {height}, tilted back (face up) about "
                                  "45 deg so the overhead unit sees it too",
                                  link_pose(spec, eye_mm=eye, k=n_link, rng=rng)))
            n_link += 1
            continue
        roll = float(rng.uniform(-15, 15))
        if aimed:
            cam_id = aimed[n_aimed % len(aimed)]
            cell = AIM_CELLS[(n_aimed // len(aimed)) % len(AIM_CELLS)]
            cam, T_tc = aim[cam_id]  # type: ignore[index]
            n_aimed += 1
            plan.append(Placement(f"seat_{k:02d}", "seat",
                                  f"hold the board near the child's seat so it covers {_cell_words(cell)} of "
                                  f"{cam_id}'s image, tilted about 30 deg",
                                  aimed_pose(spec, camera=cam, T_table_cam=T_tc, cell=cell,
                                             distance_mm=float(rng.uniform(420, 560)),
                                             tilt_deg=float(rng.uniform(20, 40)),
                                             tilt_axis_deg=float(rng.uniform(0, 360)), roll_deg=roll)))
            continue
        # Turn the board toward each face camera in turn (azimuths -32, 0, +32) so every lens
        # gets tilted, well-spread views; the jitter keeps views distinct.
        yaw = (-32.0, 0.0, 32.0)[k % 3] + float(rng.uniform(-10, 10))
        c = eye + np.array([rng.uniform(150, 260), rng.uniform(-120, 120), rng.uniform(-170, -60)])
        plan.append(Placement(f"seat_{k:02d}", "seat",
                              f"hold the board at the child's seat facing the cameras, turned {yaw:+.0f} deg",
                              seat_pose(spec, centre_mm=c, tilt_back_deg=float(rng.uniform(-10, 20)), yaw_deg=yaw,
                                        roll_deg=roll)))
    return plan


def _cell_words(cell: tuple[float, float]) -> str:
    row = "top" if cell[1] < 0.4 else ("bottom" if cell[1] > 0.6 else "middle")
    col = "left" if cell[0] < 0.4 else ("right" if cell[0] > 0.6 else "centre")
    return "the centre" if (row, col) == ("middle", "centre") else f"the {row}-{col}"


TARGET_VIEWS = {"robot": "robot", "therapist": "therapist"}  # target id -> view id
TARGET_INSTRUCTIONS = {
    "robot": "hold the board flat against the robot's face, printed side toward the child",
    "therapist": "hold the board at the therapist's head height in their seat, facing the table",
}


def board_centre_in_table(views: list[BoardView], bundle: BundleResult, spec: BoardSpec, *,
                          view_id: str) -> tuple[np.ndarray, np.ndarray, list[str]]:
    """(centre mm, board normal (into the board), sensors used) averaged over the sensors that see it."""
    centre_b = np.array([spec.width_mm / 2.0, spec.height_mm / 2.0, 0.0])
    cs, ns, used = [], [], []
    for v in views:
        if v.view_id != view_id or v.sensor_id not in bundle.T_table_sensor:
            continue
        T_sb, _ = board_pose_pnp(v, bundle.cameras[v.sensor_id], spec)
        T_tb = bundle.T_table_sensor[v.sensor_id] @ T_sb
        cs.append(T_tb.apply(centre_b))
        ns.append(T_tb.R[:, 2])
        used.append(v.sensor_id)
    if not cs:
        raise CalibrationError(f"no calibrated sensor sees the board in view {view_id!r}",
                               todo=f"hold the board at the {view_id} where the depth units see it and capture again")
    n = np.mean(ns, axis=0)
    return np.mean(cs, axis=0), n / np.linalg.norm(n), used


def locate_targets(views: list[BoardView], bundle: BundleResult, spec: BoardSpec, *, rig: Rig,
                   head_depth_mm: float = 90.0) -> dict[str, Target]:
    """The rig's targets with positions measured where their views exist; others stay as in ``rig``."""
    out = dict(rig.targets)
    have = {v.view_id for v in views}
    for tid, vid in TARGET_VIEWS.items():
        if vid not in have:
            continue
        centre, normal, used = board_centre_in_table(views, bundle, spec, view_id=vid)
        # Board z points into the board, i.e. into the robot's face: its centre is behind the board.
        pos = centre + head_depth_mm * normal if tid == "robot" else centre
        old = rig.targets.get(tid)
        kind = old.kind if old else ("robot" if tid == "robot" else "therapist")
        size = old.size_mm if old else np.array([200.0, 200.0, 250.0])
        out[tid] = Target(tid, kind, pos, size, old.label if old else tid)
        logger.info("target %s at (%.0f, %.0f, %.0f) mm from %s", tid, *pos, used)
    return out
