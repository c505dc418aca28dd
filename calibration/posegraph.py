"""The pose graph: sensors and board placements, linked by detections; first poses by chaining.

Nodes are the sensors and the board placements (views); an edge is one sensor's detection of
one placement (its PnP pose). The anchor placement is the board lying at the table centre,
which defines the table frame; every other pose is reached by walking the graph from it,
strongest edges (most corners) first. Sensors the walk cannot reach are reported with the
views that would connect them.
"""

from __future__ import annotations

import heapq
import logging
from dataclasses import dataclass

import cv2
import numpy as np

from gazetable.calibration.board import BoardSpec, corner_points_mm
from gazetable.calibration.detect import BoardView
from gazetable.calibration.errors import CalibrationError
from gazetable.core.camera import CameraModel
from gazetable.core.geometry import Pose

logger = logging.getLogger(__name__)

ANCHOR_VIEW = "table"  # view id of the board lying at the table centre


def T_table_board_anchor(spec: BoardSpec) -> Pose:
    """Where the anchor board lies: centred on the table, its x toward the robot, printed side up.

    Board z points into the board, so face-up means board z = -table z and board y = -table y.
    """
    R = np.diag([1.0, -1.0, -1.0])
    centre = np.array([spec.width_mm / 2.0, spec.height_mm / 2.0, 0.0])
    return Pose(R, -R @ centre)


def board_pose_pnp(view: BoardView, camera: CameraModel, spec: BoardSpec) -> tuple[Pose, float]:
    """``T_sensor_board`` of one detection and its reprojection RMS (px)."""
    obj = corner_points_mm(spec)[view.ids]
    ok, rvec, tvec = cv2.solvePnP(obj, view.corners_px, camera.K, camera.D, flags=cv2.SOLVEPNP_IPPE)
    if not ok:
        raise CalibrationError(f"view {view.view_id}: board pose not solvable", sensor=view.sensor_id,
                               todo="discard this view and capture another with more of the board visible")
    rvec, tvec = cv2.solvePnPRefineLM(obj, view.corners_px, camera.K, camera.D, rvec, tvec)
    proj, _ = cv2.projectPoints(obj, rvec, tvec, camera.K, camera.D)
    rms = float(np.sqrt(np.mean(np.sum((proj.reshape(-1, 2) - view.corners_px) ** 2, axis=1))))
    return Pose.from_rvec(rvec, tvec), rms


@dataclass(slots=True)
class Connectivity:
    """Which sensors the anchor reaches, and for the others what to capture."""

    connected: list[str]
    unconnected: list[str]
    advice: list[str]

    @property
    def ok(self) -> bool:
        return not self.unconnected


def connectivity(views: list[BoardView], sensor_ids: list[str], *, anchor: str = ANCHOR_VIEW) -> Connectivity:
    """Walk sensor-view links from the anchor placement; name what is missing."""
    by_view: dict[str, set[str]] = {}
    for v in views:
        by_view.setdefault(v.view_id, set()).add(v.sensor_id)
    advice: list[str] = []
    if anchor not in by_view:
        return Connectivity([], list(sensor_ids), [
            f"no sensor sees the board lying at the table centre (view {anchor!r}): lay it flat at the centre, "
            "printed side up, its x arrow toward the robot, and capture it with the overhead depth unit"])
    seen_views = {anchor}
    reached = set(by_view[anchor])
    frontier = list(reached)
    while frontier:
        s = frontier.pop()
        for vid, sensors in by_view.items():
            if vid not in seen_views and s in sensors:
                seen_views.add(vid)
                new = sensors - reached
                reached |= new
                frontier.extend(new)
    unconnected = [s for s in sensor_ids if s not in reached]
    connected = [s for s in sensor_ids if s in reached]
    for s in unconnected:
        own = sorted(vid for vid, ss in by_view.items() if s in ss)
        peers = ", ".join(connected) or "the overhead depth unit"
        if own:
            advice.append(f"{s} sees the board only in views {own[:4]} that no connected sensor sees: hold the board "
                          f"where {s} and one of {peers} see it at the same time")
        else:
            advice.append(f"{s} has not seen the board: hold it at the child's seat facing {s}, tilted so one of "
                          f"{peers} also sees it")
    return Connectivity(connected, unconnected, advice)


def initial_poses(views: list[BoardView], cameras: dict[str, CameraModel], spec: BoardSpec, *,
                  anchor: str = ANCHOR_VIEW) -> tuple[dict[str, Pose], dict[str, Pose]]:
    """First ``T_table_sensor`` per sensor and ``T_table_board`` per view by chaining PnP poses.

    Raises:
        CalibrationError: a configured sensor is not connected to the anchor through the views.
    """
    sensors = sorted(cameras)
    conn = connectivity(views, sensors, anchor=anchor)
    if not conn.ok:
        raise CalibrationError(f"sensor(s) {conn.unconnected} not connected to the table frame",
                               sensor=",".join(conn.unconnected), todo="; ".join(conn.advice))
    edges: dict[tuple[str, str], tuple[Pose, int]] = {}
    for v in views:
        if v.sensor_id in cameras:
            try:
                T_sb, _ = board_pose_pnp(v, cameras[v.sensor_id], spec)
            except CalibrationError as exc:  # one bad view must not stop the solve; the walk skips it
                logger.warning("%s", exc)
                continue
            edges[(v.sensor_id, v.view_id)] = (T_sb, v.n)
    sensor_pose: dict[str, Pose] = {}
    view_pose: dict[str, Pose] = {anchor: T_table_board_anchor(spec)}
    # Best-first walk (a maximum spanning tree on corner counts): strong links set the poses.
    heap: list[tuple[int, str, str, str]] = []

    def push_from(kind: str, node: str) -> None:
        for (s, vid), (_, n) in edges.items():
            if kind == "view" and vid == node and s not in sensor_pose:
                heapq.heappush(heap, (-n, "sensor", s, vid))
            elif kind == "sensor" and s == node and vid not in view_pose:
                heapq.heappush(heap, (-n, "view", vid, s))

    push_from("view", anchor)
    while heap:
        _, kind, node, via = heapq.heappop(heap)
        if kind == "sensor" and node not in sensor_pose:
            T_sb, _ = edges[(node, via)]
            sensor_pose[node] = view_pose[via] @ T_sb.inverse()
            push_from("sensor", node)
        elif kind == "view" and node not in view_pose:
            T_sb, _ = edges[(via, node)]
            view_pose[node] = sensor_pose[via] @ T_sb
            push_from("view", node)
    lost = [s for s in sensors if s not in sensor_pose]
    if lost:
        raise CalibrationError(f"sensor(s) {lost}: no usable board pose links them to the table frame",
                               sensor=",".join(lost), todo="capture more views where they and a linked sensor see "
                                                           "most of the board")
    logger.info("pose graph: %d sensors, %d placements chained from %r", len(sensor_pose), len(view_pose), anchor)
    return sensor_pose, view_pose
