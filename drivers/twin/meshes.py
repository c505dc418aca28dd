"""Triangle meshes of simple solids (built once, vectorised), in their own frame, mm.

Every mesh is ``(vertices (N, 3), normals (N, 3), uv (N, 2), triangles (T, 3) int32)`` with
outward normals and counter-clockwise faces seen from outside.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass

import numpy as np

logger = logging.getLogger(__name__)


@dataclass(frozen=True, slots=True)
class Mesh:
    vertices: np.ndarray
    normals: np.ndarray
    uv: np.ndarray
    triangles: np.ndarray



def _grid_triangles(rows: int, cols: int) -> np.ndarray:
    r, c = np.meshgrid(np.arange(rows - 1), np.arange(cols - 1), indexing="ij")
    a = (r * cols + c).reshape(-1)
    b, d, e = a + 1, a + cols, a + cols + 1
    return np.concatenate([np.stack([a, d, b], 1), np.stack([b, d, e], 1)]).astype(np.int32)


def ellipsoid(axes_mm: np.ndarray, *, rows: int = 24, cols: int = 36) -> Mesh:
    """Ellipsoid centred at the origin; ``uv`` = (longitude, latitude) in 0..1."""
    lat = np.linspace(np.pi / 2, -np.pi / 2, rows)
    lon = np.linspace(-np.pi, np.pi, cols)
    la, lo = np.meshgrid(lat, lon, indexing="ij")
    unit = np.stack([np.cos(la) * np.cos(lo), np.cos(la) * np.sin(lo), np.sin(la)], axis=-1).reshape(-1, 3)
    ax = np.asarray(axes_mm, dtype=np.float64)
    v = unit * ax
    n = unit / ax
    n /= np.linalg.norm(n, axis=1, keepdims=True)
    uv = np.stack([(lo.reshape(-1) + np.pi) / (2 * np.pi), (la.reshape(-1) + np.pi / 2) / np.pi], axis=1)
    tris = _grid_triangles(rows, cols)
    return Mesh(v, n, uv, tris[:, [0, 2, 1]].copy())


def sphere(radius_mm: float, *, rows: int = 24, cols: int = 36) -> Mesh:
    return ellipsoid(np.full(3, radius_mm), rows=rows, cols=cols)


def box(size_mm: np.ndarray) -> Mesh:
    """Axis-aligned box centred at the origin; uv spans each face 0..1."""
    sx, sy, sz = np.asarray(size_mm, dtype=np.float64) / 2.0
    faces = []
    for axis in range(3):
        for sign in (-1.0, 1.0):
            n = np.zeros(3)
            n[axis] = sign
            u_ax, v_ax = [a for a in range(3) if a != axis]
            corners = []
            for cu, cv in ((-1, -1), (1, -1), (1, 1), (-1, 1)):
                p = np.zeros(3)
                p[axis] = sign
                p[u_ax], p[v_ax] = cu, cv
                corners.append(p)
            corners = np.array(corners) * [sx, sy, sz]
            tri = np.array([[0, 1, 2], [0, 2, 3]])
            if np.dot(np.cross(corners[1] - corners[0], corners[2] - corners[0]), n) < 0:
                tri = tri[:, ::-1]
            faces.append((corners, np.tile(n, (4, 1)), np.array([[0, 0], [1, 0], [1, 1], [0, 1]], float), tri))
    return _merge(faces)


def cylinder(radius_mm: float, height_mm: float, *, segments: int = 32) -> Mesh:
    """Upright cylinder (axis z) from z = 0 to ``height_mm``, with caps."""
    a = np.linspace(0.0, 2 * np.pi, segments + 1)
    ring = np.stack([np.cos(a), np.sin(a), np.zeros_like(a)], axis=1)
    side_v = np.concatenate([ring * radius_mm, ring * radius_mm + [0, 0, height_mm]])
    side_n = np.concatenate([ring, ring])
    side_uv = np.concatenate([np.stack([a / (2 * np.pi), np.zeros_like(a)], 1), np.stack([a / (2 * np.pi), np.ones_like(a)], 1)])
    side_t = _grid_triangles(2, segments + 1)[:, [0, 2, 1]]
    parts = [(side_v, side_n, side_uv, side_t)]
    for z, s in ((0.0, -1.0), (height_mm, 1.0)):
        cv = np.concatenate([[[0.0, 0.0, z]], ring[:-1] * radius_mm + [0, 0, z]])
        k = np.arange(segments)
        t = np.stack([np.zeros(segments, int), 1 + k, 1 + (k + 1) % segments], 1)
        if s < 0:
            t = t[:, ::-1]
        parts.append((cv, np.tile([0.0, 0.0, s], (segments + 1, 1)), 0.5 + 0.5 * cv[:, :2] / radius_mm, t))
    return _merge(parts)


def _merge(parts: list[tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]]) -> Mesh:
    vs, ns, uvs, ts, off = [], [], [], [], 0
    for v, n, uv, t in parts:
        vs.append(v)
        ns.append(n)
        uvs.append(uv)
        ts.append(np.asarray(t) + off)
        off += len(v)
    return Mesh(np.concatenate(vs), np.concatenate(ns), np.concatenate(uvs), np.concatenate(ts).astype(np.int32))


def triangle_normals(v: np.ndarray, tris: np.ndarray) -> np.ndarray:
    """Smooth per-vertex normals of an indexed mesh (vectorised scatter-add)."""
    fn = np.cross(v[tris[:, 1]] - v[tris[:, 0]], v[tris[:, 2]] - v[tris[:, 0]])
    n = np.zeros_like(v)
    for k in range(3):
        np.add.at(n, tris[:, k], fn)
    return n / np.maximum(np.linalg.norm(n, axis=1, keepdims=True), 1e-12)
