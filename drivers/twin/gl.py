"""OpenGL offscreen renderer of the twin (moderngl on Mesa's llvmpipe, EGL, no GPU needed).

One pass writes three targets (multiple render targets): colour (RGBA8), a per-pixel integer
id (uint16, see :mod:`.ids`) and camera-frame z in mm (float32). The scene is drawn through an
ideal pinhole slightly wider than the sensor; lens distortion is then applied by remapping per
the rig's :class:`~gazetable.core.camera.CameraModel` (linear for colour, nearest for ids and z),
so a projected 3D point lands exactly where the camera model says.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass

import cv2
import moderngl
import numpy as np

from gazetable.core.camera import CameraModel
from gazetable.core.geometry import Pose
from gazetable.drivers.twin.meshes import Mesh

logger = logging.getLogger(__name__)

NEAR_MM, FAR_MM = 20.0, 20000.0

VERTEX_SHADER = """
#version 330
uniform mat4 u_model;  // table <- object
uniform mat4 u_view;   // camera (OpenCV axes) <- table
uniform mat4 u_proj;
in vec3 in_pos; in vec3 in_normal; in vec2 in_uv; in float in_aux;
out vec3 v_world; out vec3 v_normal; out vec2 v_uv; out float v_aux; out vec3 v_local; out float v_z;
void main() {
    vec4 w = u_model * vec4(in_pos, 1.0);
    vec4 c = u_view * w;
    v_world = w.xyz; v_normal = mat3(u_model) * in_normal; v_uv = in_uv; v_aux = in_aux;
    v_local = in_pos; v_z = c.z;
    gl_Position = u_proj * c;
}
"""

FRAGMENT_SHADER = """
// MODE (set by #define per program, so llvmpipe never runs the other materials' code):
// 0 flat, 1 face photo, 2 eye, 3 table pattern, 4 cranium, 5 emissive, 6 texture, 7 room
uniform uint u_id;
uniform vec3 u_colour;
uniform vec3 u_colour2;    // face: skin tone; eye: iris colour; cranium: hair colour
uniform vec3 u_tint;
uniform vec4 u_eye;        // pupil angle, iris angle (rad), iris texture seed, unused
uniform vec3 u_axes;       // cranium semi-axes (mm)
uniform vec3 u_light_dir;  // toward the key light, table frame
uniform vec3 u_light2_dir;
uniform vec3 u_light_rgb;
uniform float u_ambient;
uniform vec3 u_cam_pos;
uniform sampler2D u_tex;
in vec3 v_world; in vec3 v_normal; in vec2 v_uv; in float v_aux; in vec3 v_local; in float v_z;
layout(location = 0) out vec4 f_colour;
layout(location = 1) out uint f_id;
layout(location = 2) out float f_z;
void main() {
    uint id = u_id;
#if MODE == 5
    vec3 col = u_colour;
#elif MODE == 7
    // room walls: cheap (they fill most pixels): a soft vertical gradient, no lighting
    vec3 col = u_colour * (0.82 + 0.18 * clamp(v_world.z / 2200.0, 0.0, 1.0)) * (0.97 + 0.03 * sin(v_world.x * 0.01 + v_world.y * 0.013));
#else
    vec3 n = normalize(v_normal);
    vec3 view = normalize(u_cam_pos - v_world);
    if (dot(n, view) < 0.0) n = -n;
    vec3 albedo = u_colour;
    float shininess = 16.0; float spec_k = 0.05; float catchlight = 0.0;
#if MODE == 1
    vec3 photo = texture(u_tex, v_uv).rgb;
    albedo = mix(u_colour2, photo, clamp(v_aux, 0.0, 1.0)) * u_tint;
    spec_k = 0.08;
#elif MODE == 2
    vec3 d = normalize(v_local);
    float a = acos(clamp(d.x, -1.0, 1.0));
    float ang = atan(d.z, d.y);
    if (a < u_eye.x) { albedo = vec3(0.02); id = u_id + 2u; }
    else if (a < u_eye.y) {
        float r = (a - u_eye.x) / (u_eye.y - u_eye.x);
        float fib = 0.75 + 0.25 * sin(ang * 37.0 + u_eye.z) * sin(ang * 11.0 + r * 9.0);
        albedo = u_colour2 * fib * mix(0.55, 1.1, smoothstep(0.0, 0.35, r)) * mix(1.0, 0.45, smoothstep(0.8, 1.0, r));
        id = u_id + 1u;
    } else { albedo = vec3(0.93, 0.90, 0.86) * mix(1.0, 0.8, smoothstep(1.0, 1.8, a)); }
    shininess = 300.0; spec_k = 0.9;  // wet cornea: sharp highlight of the key light
    // The room's light near the camera, a little above it, mirrored in the cornea.
    vec3 room_light = normalize(view + vec3(0.0, 0.0, 0.35));
    catchlight = pow(max(dot(n, normalize(view + room_light)), 0.0), 2500.0) * 0.85;
#elif MODE == 3
    float g = 0.5 + 0.5 * sin(v_uv.x * 180.0 + 3.0 * sin(v_uv.y * 23.0));
    float c = mod(floor(v_uv.x * 12.0) + floor(v_uv.y * 8.0), 2.0);
    albedo = u_colour * (0.85 + 0.1 * g) * (0.94 + 0.06 * c);
#elif MODE == 4
    vec3 q = v_local / u_axes;
    float hairline = mix(-0.30, 0.30, smoothstep(-0.3, 0.55, q.x));
    if (q.z > hairline && !(abs(q.y) > 0.93 && q.z < 0.25 && q.x > -0.45)) {
        float strand = 0.8 + 0.2 * sin(atan(q.y, q.x) * 90.0);
        albedo = u_colour2 * strand; id = u_id + 1u; spec_k = 0.15;
    } else { albedo = u_colour * u_tint; }
#elif MODE == 6
    albedo = texture(u_tex, v_uv).rgb;
#endif
    float d1 = max(dot(n, normalize(u_light_dir)), 0.0);
    float d2 = max(dot(n, normalize(u_light2_dir)), 0.0);
    vec3 h = normalize(normalize(u_light_dir) + view);
    float s = pow(max(dot(n, h), 0.0), shininess) * spec_k;
    vec3 col = albedo * (u_ambient + u_light_rgb * (0.75 * d1 + 0.3 * d2)) + vec3(s + catchlight);
#endif
    f_colour = vec4(clamp(col.bgr, 0.0, 1.0), 1.0);  // BGR for OpenCV
    f_id = id;
    f_z = v_z;
}
"""
MODES = (0, 1, 2, 3, 4, 5, 6, 7)


def projection_from_K(K: np.ndarray, width: int, height: int) -> np.ndarray:
    """OpenGL clip matrix for an OpenCV camera (pixel centres at integers). Image row 0 is drawn
    at GL's bottom row, which ``glReadPixels`` returns first: the read-back needs no flip (and no
    copy). No face culling is used, so the mirrored winding does not matter."""
    fx, fy, cx, cy = K[0, 0], K[1, 1], K[0, 2], K[1, 2]
    n, f = NEAR_MM, FAR_MM
    P = np.zeros((4, 4))
    P[0, 0] = 2 * fx / width
    P[0, 2] = 2 * (cx + 0.5) / width - 1
    P[1, 1] = 2 * fy / height
    P[1, 2] = 2 * (cy + 0.5) / height - 1
    P[2, 2] = (f + n) / (f - n)
    P[2, 3] = -2 * f * n / (f - n)
    P[3, 2] = 1.0
    return P


def gl_matrix(m: np.ndarray) -> bytes:
    return np.ascontiguousarray(np.asarray(m, dtype=np.float64).T, dtype=np.float32).tobytes()


@dataclass
class GpuMesh:
    """A vertex buffer and its vertex arrays, one per shader program (made on first use)."""

    vbo: moderngl.Buffer
    n_vertices: int
    vaos: dict[int, moderngl.VertexArray]


class GlContext:
    """One EGL context, the shader program and uploaded meshes/textures."""

    def __init__(self) -> None:
        try:
            self.ctx = moderngl.create_standalone_context(backend="egl")
        except Exception as exc:  # moderngl raises plain Exception when EGL is unavailable
            raise RuntimeError(f"twin renderer: cannot create an EGL OpenGL context ({exc}); "
                               "install libegl1 and libgl1-mesa-dri") from exc
        frag = FRAGMENT_SHADER.lstrip()
        self.progs = {m: self.ctx.program(vertex_shader=VERTEX_SHADER,
                                          fragment_shader=f"#version 330\n#define MODE {m}\n{frag}") for m in MODES}
        self.ctx.enable(moderngl.DEPTH_TEST)
        logger.info("twin renderer: %s", self.ctx.info.get("GL_RENDERER", "?"))

    def upload(self, mesh: Mesh, *, aux: np.ndarray | None = None, dynamic: bool = False) -> GpuMesh:
        data = self.pack(mesh, aux=aux)
        vbo = self.ctx.buffer(data.tobytes(), dynamic=dynamic)
        return GpuMesh(vbo, len(data), {})

    def vao(self, mesh: GpuMesh, mode: int) -> moderngl.VertexArray:
        v = mesh.vaos.get(mode)
        if v is None:
            v = self.ctx.vertex_array(self.progs[mode], [(mesh.vbo, "3f 3f 2f 1f", "in_pos", "in_normal", "in_uv", "in_aux")],
                                      skip_errors=True)
            mesh.vaos[mode] = v
        return v

    def set_all(self, name: str, value: object) -> None:
        """Set a uniform in every program that uses it (per-frame values: camera, lights)."""
        for p in self.progs.values():
            if name in p:
                if isinstance(value, bytes):
                    p[name].write(value)
                else:
                    p[name].value = value

    @staticmethod
    def pack(mesh: Mesh, *, aux: np.ndarray | None = None) -> np.ndarray:
        idx = mesh.triangles.reshape(-1)
        a = np.zeros((len(idx), 1)) if aux is None else np.asarray(aux, dtype=np.float64)[idx, None]
        return np.concatenate([mesh.vertices[idx], mesh.normals[idx], mesh.uv[idx], a], axis=1).astype(np.float32)

    def texture(self, rgb: np.ndarray) -> moderngl.Texture:
        img = np.ascontiguousarray(rgb, dtype=np.uint8)
        tex = self.ctx.texture((img.shape[1], img.shape[0]), img.shape[2], img.tobytes())
        tex.build_mipmaps()
        tex.filter = (moderngl.LINEAR_MIPMAP_LINEAR, moderngl.LINEAR)
        return tex

    def release(self) -> None:
        self.ctx.release()


class CameraTarget:
    """Framebuffer, matrices and distortion maps for one sensor."""

    def __init__(self, gl: GlContext, camera: CameraModel, T_table_cam: Pose, *, margin_px: int = 4,
                 with_z: bool = True) -> None:
        self.camera = camera
        self.has_z = with_z
        self.T_table_cam = T_table_cam
        self.distorted = bool(np.any(camera.D))
        w, h = camera.width, camera.height
        if self.distorted:
            us, vs = np.meshgrid(np.arange(w, dtype=np.float64), np.arange(h, dtype=np.float64))
            xy = camera.undistort_px(np.stack([us.ravel(), vs.ravel()], axis=1))
            ideal = xy * [camera.fx, camera.fy]  # ideal pixel offsets from the principal point
            left = int(np.ceil(max(0.0, -ideal[:, 0].min() - camera.cx))) + margin_px
            top = int(np.ceil(max(0.0, -ideal[:, 1].min() - camera.cy))) + margin_px
            right = int(np.ceil(max(0.0, ideal[:, 0].max() + camera.cx - (w - 1)))) + margin_px
            bottom = int(np.ceil(max(0.0, ideal[:, 1].max() + camera.cy - (h - 1)))) + margin_px
            self.size = (w + left + right, h + top + bottom)
            self.K = np.array([[camera.fx, 0, camera.cx + left], [0, camera.fy, camera.cy + top], [0, 0, 1.0]])
            mx = (ideal[:, 0] + camera.cx + left).reshape(h, w).astype(np.float32)
            my = (ideal[:, 1] + camera.cy + top).reshape(h, w).astype(np.float32)
            self.map_lin = cv2.convertMaps(mx, my, cv2.CV_16SC2)
            self.map_near = cv2.convertMaps(mx, my, cv2.CV_16SC2, nninterpolation=True)  # rounds to nearest
        else:
            self.size = (w, h)
            self.K = camera.K
        self.proj = projection_from_K(self.K, *self.size)
        self.view = T_table_cam.inverse().matrix()
        ctx = gl.ctx
        # Sensors without depth get no z target: less to clear and write per pixel.
        targets = [ctx.renderbuffer(self.size, 4), ctx.renderbuffer(self.size, 1, dtype="u2")]
        if with_z:
            targets.append(ctx.renderbuffer(self.size, 1, dtype="f4"))
        self.fbo = ctx.framebuffer(color_attachments=targets, depth_attachment=ctx.depth_renderbuffer(self.size))

    def read(self, *, with_ids: bool = True, with_z: bool = True) -> tuple[np.ndarray, np.ndarray | None, np.ndarray | None]:
        """BGR uint8 image, uint16 ids and float32 camera z (mm, 0 = nothing) at sensor size."""
        W, H = self.size
        # The shader writes BGR order and rows top-down, so the read-back is the OpenCV image.
        bgr = np.frombuffer(self.fbo.read(components=3, attachment=0, alignment=1), np.uint8).reshape(H, W, 3)
        ids = z = None
        if with_ids:
            ids = np.frombuffer(self.fbo.read(components=1, attachment=1, dtype="u2"), np.uint16).reshape(H, W)
        if with_z and self.has_z:
            z = np.frombuffer(self.fbo.read(components=1, attachment=2, dtype="f4"), np.float32).reshape(H, W)
        if self.distorted:
            bgr = cv2.remap(bgr, *self.map_lin, cv2.INTER_LINEAR)
            if ids is not None:
                ids = cv2.remap(ids, self.map_near[0], None, cv2.INTER_NEAREST)
            if z is not None:
                z = cv2.remap(z, self.map_near[0], None, cv2.INTER_NEAREST)
        else:  # frombuffer views are read-only; frames are handed on, so give writable copies
            bgr = bgr.copy()
            ids = None if ids is None else ids.copy()
            z = None if z is None else z.copy()
        return bgr, ids, z
