"""The twin's scene: what is where at one instant, and its rendering into every sensor.

:class:`SceneState` is plain data (head pose, eye rotations, lids, objects, LED); the scenario
produces one per instant. :class:`SceneRenderer` owns the GL context and draws a state into a
sensor in one multi-target pass (colour, ids, camera z).
"""

from __future__ import annotations

import logging
from dataclasses import dataclass, field
from typing import Sequence

import moderngl
import numpy as np

from gazetable.core.geometry import Pose
from gazetable.core.rig import Rig
from gazetable.drivers.twin import ids
from gazetable.drivers.twin.eyes import EyeLooks
from gazetable.drivers.twin.gl import CameraTarget, GlContext, GpuMesh, gl_matrix
from gazetable.drivers.twin.head import HeadModel, build_head, deform_lids, photo_rgb
from gazetable.drivers.twin.meshes import Mesh, box, cylinder, ellipsoid, sphere, triangle_normals

logger = logging.getLogger(__name__)

SHAPES = ("box", "cylinder", "sphere")
ROOM_CENTRE_MM = np.array([0.0, 0.0, 700.0])
ROOM_SIZE_MM = np.array([5000.0, 4400.0, 3000.0])


@dataclass(frozen=True, slots=True)
class SceneObject:
    """A solid on the table; ``position_mm`` is the centre of its footprint on the table top."""

    object_id: str
    shape: str
    size_mm: np.ndarray  # box: x y z; cylinder: diameter, diameter, height; sphere: diameter x3
    colour_rgb: np.ndarray  # 0..1
    position_mm: np.ndarray
    yaw_deg: float = 0.0
    index: int = 0

    def centre_mm(self) -> np.ndarray:
        return self.position_mm + np.array([0.0, 0.0, self.size_mm[2] / 2.0])


@dataclass(frozen=True, slots=True)
class Lighting:
    key_dir: np.ndarray
    fill_dir: np.ndarray
    rgb: np.ndarray
    ambient: float

    @staticmethod
    def from_seed(seed: int) -> "Lighting":
        rng = np.random.default_rng(np.random.SeedSequence([seed, 0x11947]))
        az, el = rng.uniform(-60, 60), rng.uniform(35, 70)
        key = np.array([np.cos(np.radians(el)) * np.cos(np.radians(az)), np.cos(np.radians(el)) * np.sin(np.radians(az)),
                        np.sin(np.radians(el))])
        # The key light sits on the child's side of the table so the face is lit.
        key[0] = -abs(key[0]) - 0.3
        fill = np.array([-0.6, -np.sign(key[1]) * 0.7, 0.3])
        warm = rng.uniform(-0.06, 0.06)
        return Lighting(key, fill, np.array([1.0 + warm, 1.0, 1.0 - warm]) * rng.uniform(0.8, 1.05),
                        float(rng.uniform(0.48, 0.62)))


@dataclass(slots=True)
class SceneState:
    """Everything that changes over time, table frame, mm."""

    t_s: float
    T_table_head: Pose | None  # None: the child is away
    R_head_eye: dict[str, np.ndarray] = field(default_factory=dict)
    lid_upper_mm: dict[str, float] = field(default_factory=dict)
    lid_closure: dict[str, float] = field(default_factory=dict)
    objects: list[SceneObject] = field(default_factory=list)
    occluders: list[tuple[np.ndarray, np.ndarray]] = field(default_factory=list)  # (centre, size)
    led_on: dict[str, bool] = field(default_factory=dict)  # per sensor (latency applied)
    # A planar textured board (e.g. ChArUco): (T_table_board, RGB uint8 image, (width, height) mm);
    # the board frame has its origin at the image's first pixel corner, x along image columns,
    # y along rows, z out of the printed face.
    board: tuple[Pose, np.ndarray, tuple[float, float]] | None = None
    # The robot's head (x out of its face, z up); None: at the rig's point, facing the child.
    robot_head: Pose | None = None
    therapist_mm: np.ndarray | None = None  # the therapist's head centre; None: at the rig's point


def _scale_pose(pose: Pose, scale: np.ndarray) -> np.ndarray:
    m = pose.matrix()
    m[:3, :3] = m[:3, :3] * np.asarray(scale, dtype=np.float64)[None, :]
    return m


def _translate(t: np.ndarray, scale: np.ndarray | float = 1.0) -> np.ndarray:
    m = np.diag([*np.broadcast_to(np.asarray(scale, dtype=np.float64), 3), 1.0])
    m[:3, 3] = t
    return m


class SceneRenderer:
    """Draws :class:`SceneState`s into the rig's sensors (one GL context, reused)."""

    def __init__(self, rig: Rig, *, seed: int = 0, sensor_ids: list[str] | None = None,
                 head: HeadModel | None = None) -> None:
        self.rig = rig
        self.looks = EyeLooks.from_seed(seed)
        self.light = Lighting.from_seed(seed)
        wall = np.random.default_rng(np.random.SeedSequence([seed, 0x3A11])).uniform(0.45, 0.8)
        self.room_rgb = tuple(float(c) for c in np.array([1.0, 0.98, 0.93]) * wall)
        self.head: HeadModel = head if head is not None else build_head()
        self.gl = GlContext()
        sids = sensor_ids or list(rig.sensors)
        self._inside_room = {sid: bool(np.all(np.abs(rig.sensor(sid).T_table_sensor.t - ROOM_CENTRE_MM)
                                              < ROOM_SIZE_MM / 2 - 50)) for sid in sids}
        self.targets = {sid: CameraTarget(self.gl, rig.sensor(sid).camera, rig.sensor(sid).T_table_sensor,
                                          with_z=rig.sensor(sid).has_depth)
                        for sid in sids}
        up = self.gl.upload
        h = self.head
        self._face_mesh = Mesh(h.face_vertices_mm, triangle_normals(h.face_vertices_mm, h.face_triangles),
                               h.face_uv, h.face_triangles)
        self.face = up(self._face_mesh, aux=h.face_photo_weight, dynamic=True)
        self.photo = self.gl.texture(photo_rgb(h.identity))
        # Tessellation only shapes silhouettes (pupil/iris edges are per fragment), and llvmpipe
        # pays per triangle: keep spheres coarse.
        self.unit_sphere = up(sphere(1.0, rows=20, cols=28))
        self.small_sphere = up(sphere(1.0, rows=10, cols=14))
        self.unit_box = up(box(np.ones(3)))
        self.unit_cyl = up(cylinder(1.0, 1.0))
        self.cranium = up(ellipsoid(h.cranium_axes_mm, rows=24, cols=32))
        self.eyeball = up(sphere(h.eyeball_radius_mm, rows=20, cols=28))
        self._last_lids: tuple | None = None
        self._board_tex: tuple[int, moderngl.Texture] | None = None

    def close(self) -> None:
        self.gl.release()

    # -- drawing helpers -------------------------------------------------------------------
    def _draw(self, mesh: GpuMesh, model: np.ndarray, *, mode: int = 0, oid: int = 0,
              colour: Sequence[float] = (0.5, 0.5, 0.5), colour2: Sequence[float] = (0.0, 0.0, 0.0),
              tint: Sequence[float] = (1.0, 1.0, 1.0)) -> None:
        p = self.gl.progs[mode]
        p["u_model"].write(gl_matrix(model))
        p["u_id"].value = oid
        for name, val in (("u_colour", colour), ("u_colour2", colour2), ("u_tint", tint)):
            if name in p:
                p[name].value = tuple(float(c) for c in val)
        self.gl.vao(mesh, mode).render()

    def _update_face(self, state: SceneState) -> None:
        key = (tuple(sorted(state.lid_upper_mm.items())), tuple(sorted(state.lid_closure.items())))
        if key == self._last_lids:
            return
        v = deform_lids(self.head, upper_mm=state.lid_upper_mm, closure=state.lid_closure)
        h = self.head
        mesh = Mesh(v, triangle_normals(v, h.face_triangles), h.face_uv, h.face_triangles)
        self.face.vbo.write(self.gl.pack(mesh, aux=h.face_photo_weight).tobytes())
        self._last_lids = key

    def _draw_child(self, state: SceneState) -> None:
        T = state.T_table_head
        assert T is not None
        h, lk = self.head, self.looks
        self._update_face(state)
        M = T.matrix()
        skin = h.skin_rgb
        self._draw(self.face, M, mode=1, oid=ids.SKIN, colour2=skin, tint=lk.skin_tint)
        self._draw(self.cranium, M @ _translate(h.cranium_centre_mm), mode=4, oid=ids.SKIN, colour=skin,
                   colour2=lk.hair_rgb, tint=lk.skin_tint)
        ipd = h.ipd_mm
        for side in (1.0, -1.0):  # ears
            c = h.cranium_centre_mm + np.array([0.15 * ipd, side * h.cranium_axes_mm[1] * 0.97, -0.45 * ipd])
            self._draw(self.small_sphere, M @ _translate(c, [0.22 * ipd, 0.12 * ipd, 0.5 * ipd]), mode=0,
                       oid=ids.SKIN, colour=skin * lk.skin_tint * 0.95)
        neck = h.cranium_centre_mm + np.array([0.05 * ipd, 0.0, -3.5 * ipd])
        self._draw(self.unit_cyl, M @ _translate(neck, [0.9 * ipd, 0.9 * ipd, 2.3 * ipd]), mode=0, oid=ids.SKIN,
                   colour=skin * lk.skin_tint * 0.85)
        # The torso does not turn with the head: it hangs below the head position, facing +x.
        torso_c = T.t + np.array([-0.9 * ipd, 0.0, -5.0 * ipd])
        self._draw(self.unit_box, _translate(torso_c, [2.2 * ipd, 5.5 * ipd, 4.0 * ipd]), oid=ids.CLOTHES,
                   colour=(0.25, 0.35, 0.6))
        self.gl.set_all("u_eye", (float(np.arcsin(lk.pupil_radius_mm / h.eyeball_radius_mm)),
                                  float(np.arcsin(lk.iris_radius_mm / h.eyeball_radius_mm)), lk.iris_seed, 0.0))
        for eye in ("left", "right"):
            R = state.R_head_eye.get(eye, np.eye(3))
            m = np.eye(4)
            m[:3, :3] = R
            m[:3, 3] = h.eyeball_centres_mm[eye]
            self._draw(self.eyeball, M @ m, mode=2, oid=ids.EYE_BASE[eye], colour2=lk.iris_rgb)

    def _draw_static(self, state: SceneState, sensor_id: str) -> None:
        rig = self.rig
        L, W = rig.table_size_mm
        self._draw(self.unit_box, _translate([0.0, 0.0, -15.0], [L, W, 30.0]), mode=3, oid=ids.TABLE,
                   colour=(0.72, 0.55, 0.38))
        for leg in ((1, 1), (1, -1), (-1, 1), (-1, -1)):
            self._draw(self.unit_box, _translate([leg[0] * (L / 2 - 40), leg[1] * (W / 2 - 40), -380.0], [40, 40, 700]),
                       oid=ids.TABLE, colour=(0.4, 0.3, 0.2))
        # Room: floor and four walls (a big box seen from inside).
        self._draw(self.unit_box, _translate(ROOM_CENTRE_MM, ROOM_SIZE_MM), mode=7, oid=ids.ROOM,
                   colour=self.room_rgb)
        for tid, tgt in rig.targets.items():
            if tgt.kind == "robot":
                rest = np.asarray(tgt.position_mm, dtype=np.float64)
                head = state.robot_head or Pose(np.diag([-1.0, -1.0, 1.0]), rest)
                c = head.t
                r = float(np.max(tgt.size_mm)) / 2.0
                self._draw(self.unit_sphere, _translate(c, r), oid=ids.ROBOT, colour=(0.85, 0.87, 0.9))
                for side in (1.0, -1.0):  # its eyes, on the face (head frame x forward, y left)
                    self._draw(self.small_sphere, _translate(head.apply(np.array([0.85 * r, side * 0.35 * r, 0.15 * r])),
                                                             0.16 * r), oid=ids.ROBOT, colour=(0.05, 0.1, 0.2))
                self._draw(self.unit_cyl, _translate([c[0], c[1], 0.0], [0.35 * r, 0.35 * r, c[2] - r]), oid=ids.ROBOT,
                           colour=(0.6, 0.62, 0.66))
            elif tgt.kind == "therapist":
                c = np.asarray(tgt.position_mm if state.therapist_mm is None else state.therapist_mm, dtype=np.float64)
                self._draw(self.unit_sphere, _translate(c, [80.0, 75.0, 105.0]), oid=ids.THERAPIST,
                           colour=(0.8, 0.62, 0.52))
                self._draw(self.unit_box, _translate(c - [0.0, 0.0, 330.0], [250.0, 380.0, 450.0]), oid=ids.THERAPIST,
                           colour=(0.35, 0.5, 0.4))
        for obj in state.objects:
            self._draw_object(obj)
        for centre, size in state.occluders:
            self._draw(self.unit_box, _translate(centre, size), oid=ids.OCCLUDER, colour=(0.55, 0.55, 0.6))
        # Event box with its LED on a post behind the child, in view of every face camera and the
        # child's depth unit; a second light wired to it, flush in the table top by the child's
        # right hand, is the table camera's view of each flash (dark when off: plain table).
        led = rig.child_eye_mm + np.array([-170.0, 0.0, 250.0])
        self._draw(self.unit_box, _translate(led + [0.0, 0.0, -20.0], [36.0, 50.0, 40.0]), oid=ids.EVENT_BOX,
                   colour=(0.15, 0.15, 0.15))
        on = state.led_on.get(sensor_id, False)
        # A lit LED saturates the sensor: near-white core (a camera's view of a bright red LED).
        self._draw(self.small_sphere, _translate(led + [20.0, 0.0, 0.0], 12.0), mode=5 if on else 0, oid=ids.LED,
                   colour=(1.0, 0.8, 0.75) if on else (0.3, 0.06, 0.05))
        if on:
            half = np.asarray(rig.table_size_mm) / 2.0
            self._draw(self.small_sphere, _translate([-half[0] + 80.0, -half[1] + 70.0, 0.5], [16.0, 16.0, 1.0]),
                       mode=5, oid=ids.LED, colour=(1.0, 0.8, 0.75))
        if state.board is not None:
            T_b, rgb, size = state.board
            if self._board_tex is None or self._board_tex[0] != id(rgb):
                self._board_tex = (id(rgb), self.gl.texture(rgb))
            self._board_tex[1].use(0)
            self._draw(self.unit_box, _scale_pose(T_b, [size[0], size[1], 2.0]) @ _translate([0.5, 0.5, -0.5]), mode=6,
                       oid=ids.BOARD)
            self.photo.use(0)

    def _draw_object(self, obj: SceneObject) -> None:
        yaw = Pose(np.array([[np.cos(np.radians(obj.yaw_deg)), -np.sin(np.radians(obj.yaw_deg)), 0.0],
                             [np.sin(np.radians(obj.yaw_deg)), np.cos(np.radians(obj.yaw_deg)), 0.0],
                             [0.0, 0.0, 1.0]]), obj.position_mm)
        s = obj.size_mm
        oid = ids.OBJECT_BASE + obj.index
        if obj.shape == "box":
            self._draw(self.unit_box, _scale_pose(yaw, s) @ _translate([0.0, 0.0, 0.5]), oid=oid, colour=obj.colour_rgb)
        elif obj.shape == "cylinder":
            self._draw(self.unit_cyl, _scale_pose(yaw, [s[0] / 2, s[1] / 2, s[2]]), oid=oid, colour=obj.colour_rgb)
        else:
            self._draw(self.unit_sphere, _translate(obj.centre_mm(), s / 2.0), oid=oid, colour=obj.colour_rgb)

    # -- public ------------------------------------------------------------------------------
    def render(self, state: SceneState, sensor_id: str, *, with_ids: bool = True,
               with_z: bool = True) -> tuple[np.ndarray, np.ndarray | None, np.ndarray | None]:
        """BGR image, uint16 id buffer and float32 camera z (mm) of ``state`` seen by ``sensor_id``."""
        try:
            tgt = self.targets[sensor_id]
        except KeyError:
            raise KeyError(f"twin renderer: no sensor {sensor_id!r} (has {sorted(self.targets)})") from None
        tgt.fbo.use()
        if self._inside_room[sensor_id]:
            # The room box covers every pixel, so only depth needs clearing (saves ~1 ms a frame).
            on = tgt.fbo.color_mask
            tgt.fbo.color_mask = tuple((False,) * 4 for _ in on)
            tgt.fbo.clear(depth=1.0)
            tgt.fbo.color_mask = on
        else:
            tgt.fbo.clear(0.0, 0.0, 0.0, 0.0, depth=1.0)
        g = self.gl
        g.set_all("u_view", gl_matrix(tgt.view))
        g.set_all("u_proj", gl_matrix(tgt.proj))
        g.set_all("u_cam_pos", tuple(float(c) for c in tgt.T_table_cam.t))
        g.set_all("u_light_dir", tuple(float(c) for c in self.light.key_dir))
        g.set_all("u_light2_dir", tuple(float(c) for c in self.light.fill_dir))
        g.set_all("u_light_rgb", tuple(float(c) for c in self.light.rgb))
        g.set_all("u_ambient", self.light.ambient)
        g.set_all("u_axes", tuple(float(c) for c in self.head.cranium_axes_mm))
        self.photo.use(0)
        # Near things first: the depth test then rejects the room's hidden fragments early.
        if state.T_table_head is not None:
            self._draw_child(state)
        self._draw_static(state, sensor_id)
        return tgt.read(with_ids=with_ids, with_z=with_z)
