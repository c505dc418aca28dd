"""The metric 3D face model and MediaPipe landmark indices used by head pose and the eyes.

The model is MediaPipe's own canonical face mesh (468 vertices, centimetres), read from the
``geometry_pipeline_metadata_landmarks.binarypb`` inside the pinned ``face_landmarker.task``
so that the points match the landmarker's topology exactly. It is re-expressed in the head
frame used everywhere here: x forward (out of the face), y the child's left, z up, millimetres,
and scaled to a child's inter-pupillary distance.
"""

from __future__ import annotations

import logging
import zipfile
from functools import lru_cache
from pathlib import Path

import numpy as np

logger = logging.getLogger(__name__)

GEOMETRY_MEMBER = "geometry_pipeline_metadata_landmarks.binarypb"
CANONICAL_IPD_MM = 63.0  # the canonical mesh's eye-centre distance (adult)
CHILD_IPD_MM = 55.0

# Eye landmarks, rows (left eye, right eye) of the child (MediaPipe's "left" = the subject's).
# Corners: (nasal, temporal). Lids: (upper, lower) at mid-eye.
EYE_CORNERS = np.array([[362, 263], [133, 33]])
EYE_LIDS = np.array([[386, 374], [159, 145]])
IRIS_CENTRE = np.array([473, 468])
IRIS_RING = np.array([[474, 475, 476, 477], [469, 470, 471, 472]])
NOSE_BRIDGE = 168
# Points that move little with expression or gaze: nose, forehead, cheekbones, face sides, chin.
# Not the eye corners: MediaPipe moves them with the lids, and the lids follow vertical gaze, so
# with them the head's pitch (and every gaze angle measured in the head) drifted with the eyes.
RIGID_POINTS = np.array([168, 6, 197, 195, 5, 4, 1, 10, 151, 9, 8, 234, 454,
                         127, 356, 93, 323, 152, 199, 175, 50, 280, 116, 345, 123, 352, 98, 327])

# Canonical (x = subject's left, y up, z out of the face) -> head (x fwd, y left, z up).
CANONICAL_TO_HEAD = np.array([[0.0, 0.0, 1.0], [1.0, 0.0, 0.0], [0.0, 1.0, 0.0]])


class FaceModelError(RuntimeError):
    """The model file does not hold a usable canonical mesh."""


def _varint(buf: bytes, i: int) -> tuple[int, int]:
    result = shift = 0
    while True:
        if i >= len(buf):
            raise FaceModelError("truncated varint")
        c = buf[i]
        i += 1
        result |= (c & 0x7F) << shift
        shift += 7
        if c < 0x80:
            return result, i


def _fields(buf: bytes) -> list[tuple[int, int, bytes | int]]:
    """Minimal protobuf wire-format reader (mediapipe ships no Python protos for this file)."""
    out: list[tuple[int, int, bytes | int]] = []
    i = 0
    while i < len(buf):
        key, i = _varint(buf, i)
        num, wire = key >> 3, key & 7
        if wire == 0:
            val, i = _varint(buf, i)
            out.append((num, wire, val))
        elif wire == 2:
            n, i = _varint(buf, i)
            out.append((num, wire, buf[i:i + n]))
            i += n
        elif wire == 5:
            out.append((num, wire, buf[i:i + 4]))
            i += 4
        elif wire == 1:
            out.append((num, wire, buf[i:i + 8]))
            i += 8
        else:
            raise FaceModelError(f"unsupported protobuf wire type {wire}")
    return out


@lru_cache(maxsize=4)
def canonical_mesh_cm(model_path: Path) -> np.ndarray:
    """The 468 canonical vertices (cm, canonical axes) from the landmarker bundle."""
    try:
        with zipfile.ZipFile(model_path) as z:
            blob = z.read(GEOMETRY_MEMBER)
    except (OSError, KeyError, zipfile.BadZipFile) as exc:
        raise FaceModelError(f"{model_path}: cannot read {GEOMETRY_MEMBER}: {exc}") from None
    try:
        mesh = next(v for n, w, v in _fields(blob) if n == 1 and w == 2)
        parts = _fields(mesh)  # type: ignore[arg-type]
        floats = b"".join(v for n, w, v in parts if n == 3 and w == 5)  # type: ignore[misc]
        packed = [v for n, w, v in parts if n == 3 and w == 2]
        data = np.frombuffer(floats or b"".join(packed), dtype="<f4")  # type: ignore[arg-type]
        verts = data.reshape(-1, 5)[:, :3].astype(np.float64)  # VERTEX_PT: x y z u v
    except (StopIteration, ValueError, FaceModelError) as exc:
        raise FaceModelError(f"{model_path}: {GEOMETRY_MEMBER} has no canonical mesh ({exc})") from None
    if verts.shape != (468, 3):
        raise FaceModelError(f"{model_path}: canonical mesh has {verts.shape[0]} vertices, expected 468")
    return verts


def head_model_mm(model_path: Path, *, ipd_mm: float = CHILD_IPD_MM) -> np.ndarray:
    """The canonical mesh in the head frame (mm), scaled to ``ipd_mm``; origin at mid-eye.

    Origin at the midpoint of the eye centres (corner midpoints) so that the head pose's
    translation is the gaze origin.
    """
    pts = canonical_mesh_cm(model_path) @ CANONICAL_TO_HEAD.T * 10.0
    eyes = pts[EYE_CORNERS].mean(axis=1)
    ipd = float(np.linalg.norm(eyes[0] - eyes[1]))
    pts = (pts - eyes.mean(axis=0)) * (ipd_mm / ipd)
    return pts
