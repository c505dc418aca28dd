"""The dashboard's 3D scene in viser: table, sensors, targets, objects, head, gaze, heatmap.

viser works in metres with +z up, the table frame in mm with +z up: every position is divided
by 1000 on the way in. Camera frusta use OpenCV axes (+z forward, +y down), which is what viser
draws, so a sensor's ``T_table_sensor`` rotation goes in unchanged. Static parts are built once;
dynamic parts (objects, head, gaze ray and cone, heatmap) are updated in place by handle.

Every target is drawn in its palette colour (web/palette.py, colour-blind safe; the same colour
as in the live panel and the report), washed toward grey the less attention it gets; only the
current target's label shows (and any object clicked), so labels never pile up on each other.
"""

from __future__ import annotations

import logging
import math
from typing import Any

import numpy as np
import viser
import viser.transforms as vtf

from gazetable.core.rig import Rig
from gazetable.web.palette import ColourBook, rgb

logger = logging.getLogger(__name__)

MM = 1e-3
TABLE_THICKNESS_MM = 20.0
BASE_RGB = np.array([150, 150, 150], float)    # what an object nobody looks at is washed toward
MIN_TINT = 0.25                                 # the palette share of an object with no attention
HEAT_BIN_MM = 20.0
GAZE_LENGTH_MM = 1400.0


def _wxyz(R: np.ndarray) -> np.ndarray:
    return vtf.SO3.from_matrix(np.asarray(R, float)).wxyz


def _rotation_to(direction: np.ndarray) -> np.ndarray:
    """A rotation taking +z to ``direction`` (for the gaze cone)."""
    z = direction / max(float(np.linalg.norm(direction)), 1e-9)
    helper = np.array([1.0, 0.0, 0.0]) if abs(z[0]) < 0.9 else np.array([0.0, 1.0, 0.0])
    x = np.cross(helper, z)
    x /= np.linalg.norm(x)
    return np.column_stack([x, np.cross(z, x), z])


def cone_mesh(*, segments: int = 24) -> tuple[np.ndarray, np.ndarray]:
    """A unit cone along +z: apex at 0, base radius 1 at z=1 (scaled per frame for the angle)."""
    a = np.linspace(0.0, 2 * np.pi, segments, endpoint=False)
    ring = np.column_stack([np.cos(a), np.sin(a), np.ones(segments)])
    verts = np.vstack([[0.0, 0.0, 0.0], ring]).astype(np.float32)
    i = np.arange(segments)
    faces = np.column_stack([np.zeros(segments, int), 1 + i, 1 + (i + 1) % segments]).astype(np.uint32)
    return verts, faces


def attention_rgb(hex_colour: str, p: float, *, is_target: bool = False) -> tuple[int, int, int]:
    """The target's palette colour: full for the current target, else washed toward grey by
    how little of the posterior it has."""
    if is_target:
        return rgb(hex_colour)
    w = MIN_TINT + (1.0 - MIN_TINT) * float(np.clip(p, 0.0, 1.0)) * 0.6
    c = (1 - w) * BASE_RGB + w * np.asarray(rgb(hex_colour), float)
    return int(c[0]), int(c[1]), int(c[2])


class SceneView:
    """Owns the scene nodes; ``update_*`` methods are cheap and may be called from any thread."""

    def __init__(self, server: viser.ViserServer, rig: Rig, *, colours: ColourBook | None = None) -> None:
        self.server = server
        self.rig = rig
        self._objects: dict[str, tuple[Any, Any]] = {}
        self.book = colours or ColourBook(rig.targets)
        self._pinned: set[str] = set()  # objects whose label a click keeps on
        self._heat = np.zeros((0, 0), float)
        self._heat_origin_mm = np.zeros(2)
        self._build_static()

    # -- static --------------------------------------------------------------------------------
    def _build_static(self) -> None:
        sc = self.server.scene
        sc.set_up_direction("+z")
        w, d = self.rig.table_size_mm
        sc.add_box("/table", color=(205, 185, 150), dimensions=(w * MM, d * MM, TABLE_THICKNESS_MM * MM),
                   position=(0.0, 0.0, -TABLE_THICKNESS_MM / 2 * MM), receive_shadow=False, cast_shadow=False)
        for sid, s in self.rig.sensors.items():
            cam = s.camera
            fov = 2.0 * math.atan(cam.height / (2.0 * cam.fy))
            colour = (40, 90, 200) if s.role == "face_cam" else (120, 40, 160)
            sc.add_camera_frustum(f"/sensors/{sid}", fov=fov, aspect=cam.width / cam.height, scale=0.08,
                                  color=colour, wxyz=_wxyz(s.T_table_sensor.R),
                                  position=s.T_table_sensor.t * MM)
            sc.add_label(f"/sensors/{sid}/label", sid, position=(0.0, -0.03, 0.0))
        self._targets: dict[str, Any] = {}
        for tid, t in self.rig.targets.items():
            self._targets[tid] = sc.add_box(f"/targets/{tid}", color=attention_rgb(self.colours()[tid], 0.0),
                                            dimensions=tuple(t.size_mm * MM),
                                            position=t.position_mm * MM, opacity=0.5)
            sc.add_label(f"/targets/{tid}/label", t.label or tid, position=(0.0, 0.0, t.size_mm[2] * MM / 2 + 0.03))
        self._head = sc.add_icosphere("/child/head", radius=0.08, color=(240, 200, 170),
                                      position=self.rig.child_eye_mm * MM, visible=False)
        self._head_axes = sc.add_frame("/child/head_axes", axes_length=0.12, axes_radius=0.006,
                                       position=self.rig.child_eye_mm * MM, visible=False)
        self._ray = sc.add_line_segments("/child/gaze_ray", points=np.zeros((1, 2, 3), np.float32),
                                         colors=(255, 40, 40), thickness=0.006, visible=False)
        verts, faces = cone_mesh()
        self._cone = sc.add_mesh_simple("/child/gaze_cone", vertices=verts, faces=faces, color=(255, 80, 80),
                                        opacity=0.25, side="double", visible=False, cast_shadow=False,
                                        receive_shadow=False)
        self._heat_pc = sc.add_point_cloud("/heatmap", points=np.zeros((1, 3), np.float32),
                                           colors=np.zeros((1, 3), np.uint8), point_size=HEAT_BIN_MM * MM,
                                           point_shape="square", visible=False)
        self.reset_heatmap()

    # -- dynamic -------------------------------------------------------------------------------
    def colours(self) -> dict[str, str]:
        """The palette colour of every target seen (assigned as web/palette.py does for the report)."""
        return self.book.colours()

    def _toggle_pin(self, oid: str) -> None:
        self._pinned ^= {oid}

    def update_objects(self, objects: list[dict[str, Any]], posterior: dict[str, float], map_target: str | None) -> None:
        """Boxes per object in their colours by posterior; the MAP target's label shown; gone ones removed."""
        colours = self.book.add(str(o["object_id"]) for o in objects)
        seen = set()
        for o in objects:
            oid = str(o["object_id"])
            seen.add(oid)
            centre = np.asarray(o["centroid_mm"], float) * MM
            extent = np.maximum(np.asarray(o["extent_mm"], float), 1.0) * MM
            colour = attention_rgb(colours[oid], posterior.get(oid, 0.0), is_target=oid == map_target)
            text = f"{o.get('label') or oid}  {100 * posterior.get(oid, 0.0):.0f}%"
            show = oid == map_target or oid in self._pinned
            if oid not in self._objects:
                box = self.server.scene.add_box(f"/objects/{oid}", color=colour, dimensions=tuple(extent),
                                                position=centre)
                box.on_click(lambda _ev, oid=oid: self._toggle_pin(oid))
                # raised above the box on a leader's length, so it never covers the object itself
                label = self.server.scene.add_label(f"/objects/{oid}/label", text,
                                                    position=(0.0, 0.0, extent[2] / 2 + 0.05), visible=show)
                self._objects[oid] = (box, label)
            else:
                box, label = self._objects[oid]
                box.position, box.color, box.dimensions = centre, colour, tuple(extent)
                label.text, label.visible = text, show
        for oid in [k for k in self._objects if k not in seen]:
            box, label = self._objects.pop(oid)
            label.remove()
            box.remove()
        for tid, handle in self._targets.items():
            handle.color = attention_rgb(colours[tid], posterior.get(tid, 0.0), is_target=tid == map_target)

    def update_head(self, position_mm: np.ndarray | None, R_table_head: np.ndarray | None) -> None:
        visible = position_mm is not None and bool(np.all(np.isfinite(position_mm)))
        self._head.visible = self._head_axes.visible = visible
        if visible:
            self._head.position = self._head_axes.position = np.asarray(position_mm, float) * MM
            if R_table_head is not None:
                self._head_axes.wxyz = _wxyz(R_table_head)

    def update_gaze(self, origin_mm: np.ndarray | None, direction: np.ndarray | None, *, confidence: float) -> None:
        """The ray, and a cone whose half-angle widens as confidence drops (4 deg to 15 deg)."""
        ok = (origin_mm is not None and direction is not None and bool(np.all(np.isfinite(origin_mm)))
              and bool(np.all(np.isfinite(direction))) and float(np.linalg.norm(direction)) > 1e-6)
        self._ray.visible = self._cone.visible = ok
        if not ok:
            return
        o = np.asarray(origin_mm, float)
        d = np.asarray(direction, float) / np.linalg.norm(direction)
        self._ray.points = (np.stack([o, o + d * GAZE_LENGTH_MM]) * MM).astype(np.float32)[None]
        half = math.radians(4.0 + 11.0 * (1.0 - float(np.clip(confidence, 0.0, 1.0))))
        r = math.tan(half) * GAZE_LENGTH_MM * MM
        self._cone.position = o * MM
        self._cone.wxyz = _wxyz(_rotation_to(d))
        self._cone.scale = (r, r, GAZE_LENGTH_MM * MM)
        self.add_heat(o[None], d[None])

    def reset_heatmap(self) -> None:
        w, d = self.rig.table_size_mm
        self._heat = np.zeros((int(math.ceil(w / HEAT_BIN_MM)), int(math.ceil(d / HEAT_BIN_MM))), float)
        self._heat_origin_mm = np.array([-w / 2, -d / 2])
        self._heat_pc.visible = False

    def add_heat(self, origins_mm: np.ndarray, directions: np.ndarray) -> None:
        """Accumulate where rays (N, 3) meet the table top (z = 0); vectorised over rays."""
        dz = directions[:, 2]
        down = dz < -1e-6
        if not np.any(down):
            return
        s = -origins_mm[down, 2] / dz[down]
        hit = origins_mm[down, :2] + s[:, None] * directions[down, :2]
        ij = np.floor((hit - self._heat_origin_mm) / HEAT_BIN_MM).astype(int)
        inside = (ij[:, 0] >= 0) & (ij[:, 1] >= 0) & (ij[:, 0] < self._heat.shape[0]) & (ij[:, 1] < self._heat.shape[1])
        np.add.at(self._heat, (ij[inside, 0], ij[inside, 1]), 1.0)

    def push_heatmap(self) -> None:
        """Send the heatmap as points (one per non-empty bin, colour by share); call a few times a second."""
        i, j = np.nonzero(self._heat)
        if i.size == 0:
            return
        v = self._heat[i, j] / self._heat.max()
        xy = self._heat_origin_mm + (np.column_stack([i, j]) + 0.5) * HEAT_BIN_MM
        pts = np.column_stack([xy, np.full(i.size, 2.0)]) * MM
        cols = np.column_stack([255 * v, 64 + 128 * (1 - v), 255 * (1 - v)]).astype(np.uint8)
        self._heat_pc.points = pts.astype(np.float32)
        self._heat_pc.colors = cols
        self._heat_pc.visible = True
