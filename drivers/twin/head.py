"""A metric 3D head built from a real face photo: an identity (``IDENTITIES``).

Two frontal portraits ship with the libraries we depend on: ``astronaut`` (``skimage.data``,
the face every accuracy figure was tuned on) and ``grace_hopper`` (matplotlib's
``mpl-data/sample_data/grace_hopper.jpg``, held out: never used for tuning). The face is
MediaPipe's 478-landmark mesh of the photo (landmarked once, the cached landmarks ship in
``assets/``; triangles from MediaPipe's own tessellation), frontalised with the photo's facial
transformation, scaled to a chosen inter-pupillary distance and textured with the photo itself.
Child proportions: ``lower_face_scale`` shortens the face below the eyes (a 5-8 year old's
midface and jaw are smaller relative to the eyes than an adult's) and ``eyeball_radius_mm`` sets
the eye's size (axial length about 22 mm at that age against 24 mm in adults). Around it: an ellipsoid cranium
with hair, ears and a neck, so silhouettes look like a head. Where the photo saw the face very
obliquely, the texture fades to the measured skin tone instead of stretching.

Head frame: origin at the midpoint of the two iris centres, x forward (out of the face), y to
the person's left, z up, millimetres. The eyes and lids are animated by :mod:`.eyes`.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass
from functools import lru_cache
from pathlib import Path

import numpy as np


logger = logging.getLogger(__name__)

# Built once, offline, by build_landmarks_asset (MediaPipe on the photo); 7 kB each.
ASSET_DIR = Path(__file__).parent / "assets"
IDENTITIES = ("astronaut", "grace_hopper")
TUNING_IDENTITY = "astronaut"
HELD_OUT_IDENTITY = "grace_hopper"

# MediaPipe landmark indices (the person's right eye is on the photo's left).
IRIS_RIGHT, IRIS_LEFT = 468, 473
EYE_UPPER = {"right": [246, 161, 160, 159, 158, 157, 173], "left": [466, 388, 387, 386, 385, 384, 398]}
EYE_LOWER = {"right": [7, 163, 144, 145, 153, 154, 155], "left": [249, 390, 373, 374, 380, 381, 382]}
EYE_CORNERS = {"right": (33, 133), "left": (263, 362)}  # (outer, inner)
EYEBALL_RADIUS_MM = 12.0
# MediaPipe's relative z is flatter than a real face: with 1.3x relief the landmarker reads the
# render's head yaw within ~1-2 deg at 30 deg (measured; 1.0 read ~4 deg low, 1.6 ~2 deg high).
DEPTH_GAIN = 1.3
IRIS_RADIUS_MM = 5.85
LOWER_FACE_FROM_IPD = 0.2  # the face below the eyes starts this far (x ipd) under the iris line


class HeadAssetError(RuntimeError):
    """The head asset is missing or unusable; says how to rebuild it."""


@dataclass(frozen=True, slots=True)
class HeadModel:
    """Geometry of one head (head frame, mm); arrays are float64 unless named."""

    face_vertices_mm: np.ndarray      # (478, 3) incl. iris points (unused by the mesh)
    face_uv: np.ndarray               # (478, 2) texture coordinates into the photo
    face_photo_weight: np.ndarray     # (478,) 1 = photo texel, 0 = skin tone (oblique in photo)
    face_triangles: np.ndarray        # (T, 3) int32, eye openings removed
    lid_upper_weight: dict[str, np.ndarray]  # per eye (478,) weight of the upper-lid motion
    lid_lower_weight: dict[str, np.ndarray]
    lid_gap_mm: dict[str, np.ndarray]        # per eye (478,) upper-to-lower lid gap below a vertex
    eyeball_centres_mm: dict[str, np.ndarray]
    eye_corners_mm: dict[str, np.ndarray]    # (2, 3): outer, inner
    cranium_centre_mm: np.ndarray
    cranium_axes_mm: np.ndarray
    ipd_mm: float
    skin_rgb: np.ndarray              # mean skin colour of the photo, 0..1
    identity: str = TUNING_IDENTITY
    eyeball_radius_mm: float = EYEBALL_RADIUS_MM


def _check_identity(identity: str) -> None:
    if identity not in IDENTITIES:
        raise HeadAssetError(f"unknown face identity {identity!r}; known: {list(IDENTITIES)}")


def landmarks_asset(identity: str) -> Path:
    _check_identity(identity)
    return ASSET_DIR / f"{identity}_landmarks.npz"


@lru_cache(maxsize=len(IDENTITIES))
def _photo_landmarks(identity: str) -> tuple[np.ndarray, np.ndarray, int, int]:
    """Normalised landmarks, the photo's head transform, and the photo's width and height."""
    path = landmarks_asset(identity)
    if not path.is_file():
        raise HeadAssetError(f"{path} missing; run `python -m gazetable.drivers.twin.head --identity {identity}`")
    d = np.load(path)
    lms, T, size = d["landmarks"], d["transform"], d["image_size"]
    if lms.shape != (478, 3) or T.shape != (4, 4):
        raise HeadAssetError(f"{path}: landmarks {lms.shape}, transform {T.shape}; expected (478,3), (4,4)")
    return lms, T, int(size[1]), int(size[0])


@lru_cache(maxsize=1)
def face_triangles() -> np.ndarray:
    """MediaPipe's tessellation (852 triangles over the 468 mesh points)."""
    from mediapipe.tasks.python.vision.face_landmarker import FaceLandmarksConnections as C
    edges = np.array([[c.start, c.end] for c in C.FACE_LANDMARKS_TESSELATION], dtype=np.int32)
    return edges.reshape(-1, 3, 2)[:, :, 0].copy()


@lru_cache(maxsize=len(IDENTITIES))
def photo_rgb(identity: str = TUNING_IDENTITY) -> np.ndarray:
    """The identity's face photo (RGB uint8; astronaut 512x512, grace_hopper 512 wide, 600 high)."""
    _check_identity(identity)
    if identity == "astronaut":
        import skimage.data
        return np.ascontiguousarray(skimage.data.astronaut())
    import cv2
    from matplotlib import cbook

    path = cbook.get_sample_data("grace_hopper.jpg", asfileobj=False)
    bgr = cv2.imread(str(path), cv2.IMREAD_COLOR)
    if bgr is None:
        raise HeadAssetError(f"{path}: cannot read matplotlib's sample photo")
    return np.ascontiguousarray(bgr[:, :, ::-1])


def _vertex_normals(v: np.ndarray, tris: np.ndarray) -> np.ndarray:
    fn = np.cross(v[tris[:, 1]] - v[tris[:, 0]], v[tris[:, 2]] - v[tris[:, 0]])
    n = np.zeros_like(v)
    for k in range(3):
        np.add.at(n, tris[:, k], fn)
    return n / np.maximum(np.linalg.norm(n, axis=1, keepdims=True), 1e-12)


def _inside_polygon(pts: np.ndarray, poly: np.ndarray) -> np.ndarray:
    """Even-odd rule, vectorised over points (N, 2) and polygon edges (M, 2)."""
    x, y = pts[:, 0:1], pts[:, 1:2]
    x0, y0 = poly[:, 0], poly[:, 1]
    x1, y1 = np.roll(x0, -1), np.roll(y0, -1)
    cond = (y0 > y) != (y1 > y)
    xint = x0 + (y - y0) * (x1 - x0) / np.where(y1 == y0, 1e-12, y1 - y0)
    return (np.sum(cond & (x < xint), axis=1) % 2) == 1


def _lid_weights(v: np.ndarray, eye: str) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    up, lo = v[EYE_UPPER[eye]], v[EYE_LOWER[eye]]
    outer, inner = EYE_CORNERS[eye]
    # Distance in the y-z plane to the upper / lower lid polylines (sampled densely).
    def dist_to(line: np.ndarray) -> np.ndarray:
        seg = np.concatenate([[v[outer]], line, [v[inner]]])
        t = np.linspace(0.0, 1.0, 8)[:, None, None]
        s = (seg[:-1][None] * (1 - t) + seg[1:][None] * t).reshape(-1, 3)
        return np.min(np.linalg.norm(v[:, None, 1:] - s[None, :, 1:], axis=2), axis=1)
    lid_h = float(np.ptp(np.concatenate([up, lo])[:, 2]))
    mid_z = 0.5 * (v[outer, 2] + v[inner, 2])
    y_lo, y_hi = sorted((v[outer, 1], v[inner, 1]))
    within = np.clip(1.0 - np.maximum(np.maximum(y_lo - v[:, 1], v[:, 1] - y_hi), 0.0) / 3.0, 0.0, 1.0)
    fall = 0.55 * lid_h + 1e-6
    w_up = np.exp(-(dist_to(up) / fall) ** 2) * (v[:, 2] > mid_z) * within
    w_lo = np.exp(-(dist_to(lo) / fall) ** 2) * (v[:, 2] <= mid_z) * within
    w_up[EYE_UPPER[eye]] = 1.0
    w_lo[EYE_LOWER[eye]] = 1.0
    w_up[[outer, inner]] = 0.0
    w_lo[[outer, inner]] = 0.0
    lo_sorted = lo[np.argsort(lo[:, 1])]
    gap = np.clip(v[:, 2] - np.interp(v[:, 1], lo_sorted[:, 1], lo_sorted[:, 2]), 0.0, None)
    return w_up, w_lo, gap


@lru_cache(maxsize=8)
def build_head(ipd_mm: float = 55.0, *, depth_gain: float = DEPTH_GAIN, identity: str = TUNING_IDENTITY,
               lower_face_scale: float = 1.0, eyeball_radius_mm: float = EYEBALL_RADIUS_MM) -> HeadModel:
    """The head scaled so the iris centres are ``ipd_mm`` apart (child about 52-55, adult 63).

    ``depth_gain`` scales the face's relief (0 gives a flat photo card, a benchmark baseline);
    ``lower_face_scale`` the face's height below the eyes; ``eyeball_radius_mm`` the eyes.
    """
    lms, T, width, height = _photo_landmarks(identity)
    px = lms * np.array([width, height, width * depth_gain])  # MediaPipe z is on the x scale
    cam = np.stack([px[:, 0], -px[:, 1], -px[:, 2]], axis=1)  # OpenGL-like: y up, z to viewer
    cam -= 0.5 * (cam[IRIS_LEFT] + cam[IRIS_RIGHT])
    front = cam @ T[:3, :3]  # R^T p per row: undo the photo's head rotation
    head = np.stack([front[:, 2], front[:, 0], front[:, 1]], axis=1)
    scale = ipd_mm / np.linalg.norm(head[IRIS_LEFT] - head[IRIS_RIGHT])
    v = head * scale
    z0 = -LOWER_FACE_FROM_IPD * ipd_mm  # below the lower lids: shortened, continuously
    v[:, 2] = np.where(v[:, 2] < z0, z0 + (v[:, 2] - z0) * lower_face_scale, v[:, 2])
    tris = face_triangles()
    img = photo_rgb(identity)
    uv = lms[:, :2].copy()
    # Drop triangles inside the eye openings (the eyeballs show through).
    cen = v[tris].mean(axis=1)
    keep = np.ones(len(tris), bool)
    for eye in ("left", "right"):
        o, i = EYE_CORNERS[eye]
        poly = v[[o, *EYE_UPPER[eye], i, *EYE_LOWER[eye][::-1]], 1:]
        keep &= ~_inside_polygon(cen[:, 1:], poly)
    tris = tris[keep].astype(np.int32)
    # Orientation: normals point out of the face (+x).
    n = _vertex_normals(v, tris)
    if np.mean(n[:468, 0]) < 0:
        tris = tris[:, ::-1].copy()
        n = -n
    photo_n = n[:, [1, 2, 0]] @ T[:3, :3].T  # normals as the photo saw them (z toward the camera)
    weight = np.clip((photo_n[:, 2] - 0.30) / 0.35, 0.0, 1.0)
    uvpx = np.clip((uv * [width, height]).astype(int), 0, [width - 1, height - 1])
    frontal = weight[:468] > 0.9
    skin = img[uvpx[:468][frontal, 1], uvpx[:468][frontal, 0]].astype(np.float64)
    skin_rgb = np.median(skin, axis=0) / 255.0
    lid_up, lid_lo, gap = {}, {}, {}
    centres, corners = {}, {}
    for eye, iris in (("left", IRIS_LEFT), ("right", IRIS_RIGHT)):
        lid_up[eye], lid_lo[eye], gap[eye] = _lid_weights(v, eye)
        # The iris landmark lies on the cornea; the eyeball centre sits behind it.
        centres[eye] = v[iris] - np.array([np.sqrt(eyeball_radius_mm ** 2 - IRIS_RADIUS_MM ** 2) + 1.5, 0.0, 0.0])
        corners[eye] = v[list(EYE_CORNERS[eye])].copy()
    axes = np.empty(3)
    axes[0] = 1.6 * ipd_mm
    axes[1] = max(1.28 * ipd_mm, 1.04 * float(np.max(np.abs(v[:468, 1]))))
    axes[2] = 2.05 * ipd_mm
    zc = 0.35 * ipd_mm
    # Largest x-centre that keeps the ellipsoid behind every face vertex (bisection).
    lo_x, hi_x = -3.0 * ipd_mm, 0.0
    for _ in range(40):
        mid = 0.5 * (lo_x + hi_x)
        f = ((v[:468, 0] - mid) / axes[0]) ** 2 + (v[:468, 1] / axes[1]) ** 2 + ((v[:468, 2] - zc) / axes[2]) ** 2
        lo_x, hi_x = (mid, hi_x) if np.min(f) >= 1.0 else (lo_x, mid)
    centre = np.array([lo_x + 0.02 * ipd_mm, 0.0, zc])
    logger.debug("head ipd %.1f mm: cranium centre %s axes %s", ipd_mm, centre, axes)
    return HeadModel(v, uv, weight, tris, lid_up, lid_lo, gap, centres, corners, centre, axes, float(ipd_mm), skin_rgb,
                     identity, float(eyeball_radius_mm))


def deform_lids(head: HeadModel, *, upper_mm: dict[str, float], closure: dict[str, float]) -> np.ndarray:
    """Face vertices with the lids moved: ``upper_mm`` follows vertical gaze (+ up), ``closure``
    0 = open .. 1 = shut (blink). Lid vertices stay outside the eyeball so it never pokes through."""
    v = head.face_vertices_mm.copy()
    for eye in ("left", "right"):
        c = float(np.clip(closure.get(eye, 0.0), 0.0, 1.0))
        wu, wl, gap = head.lid_upper_weight[eye], head.lid_lower_weight[eye], head.lid_gap_mm[eye]
        dz_up = wu * (upper_mm.get(eye, 0.0) * (1.0 - c) - 0.85 * c * gap)
        dz_lo = wl * (0.5 * upper_mm.get(eye, 0.0) * (1.0 - c) + 0.15 * c * np.max(gap))
        v[:, 2] += dz_up + dz_lo
        moved = (wu + wl) > 1e-3
        ec = head.eyeball_centres_mm[eye]
        r = head.eyeball_radius_mm + 0.8
        d2 = (v[:, 1] - ec[1]) ** 2 + (v[:, 2] - ec[2]) ** 2
        x_min = ec[0] + np.sqrt(np.clip(r * r - d2, 0.0, None))
        v[:, 0] = np.where(moved & (d2 < r * r), np.maximum(v[:, 0], x_min), v[:, 0])
    return v


def build_landmarks_asset(identity: str = TUNING_IDENTITY, *, out_path: Path | None = None) -> Path:
    """Detect an identity's face landmarks and save them with the photo's head rotation."""
    import mediapipe as mp
    from mediapipe.tasks.python import BaseOptions, vision

    from gazetable.core.models import require_model

    out_path = out_path or landmarks_asset(identity)
    img = photo_rgb(identity)
    opts = vision.FaceLandmarkerOptions(base_options=BaseOptions(model_asset_path=str(require_model())),
                                        output_facial_transformation_matrixes=True, num_faces=1)
    landmarker = vision.FaceLandmarker.create_from_options(opts)
    try:
        res = landmarker.detect(mp.Image(image_format=mp.ImageFormat.SRGB, data=img))
    finally:
        landmarker.close()  # its __del__ fails at interpreter exit
    if not res.face_landmarks:
        raise RuntimeError(f"face landmarker found no face in the {identity} photo")
    lms = np.array([[p.x, p.y, p.z] for p in res.face_landmarks[0]], dtype=np.float64)
    T = np.asarray(res.facial_transformation_matrixes[0], dtype=np.float64)
    out_path.parent.mkdir(parents=True, exist_ok=True)
    np.savez_compressed(out_path, landmarks=lms, transform=T, image_size=np.array(img.shape[:2]))
    logger.info("wrote %s (%d landmarks)", out_path, len(lms))
    return out_path


if __name__ == "__main__":
    import argparse

    ap = argparse.ArgumentParser(description="Landmark an identity's photo once into assets/.")
    ap.add_argument("--identity", default=TUNING_IDENTITY, choices=IDENTITIES)
    logging.basicConfig(level=logging.INFO)
    print(build_landmarks_asset(ap.parse_args().identity))
