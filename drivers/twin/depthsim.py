"""Stereo-like depth from the renderer's z buffer: uint16 mm, 0 = invalid.

Noise grows with the square of depth as in a stereo pair (sigma_z = z^2 sigma_d / (f b)), pixels
at depth edges drop out (the matcher fails across occlusion boundaries, with ragged borders),
and a small share of random holes appears; out-of-range depths are 0. Vectorised per frame.
"""

from __future__ import annotations

import logging

import cv2
import numpy as np

logger = logging.getLogger(__name__)


def simulate_depth(z_mm: np.ndarray, *, fx_px: float, rng: np.random.Generator, baseline_mm: float = 75.0,
                   disparity_sigma_px: float = 0.08, min_mm: float = 200.0, max_mm: float = 8000.0,
                   edge_jump_mm: float = 40.0, hole_rate: float = 0.004) -> np.ndarray:
    """uint16 depth (mm) from float camera z (mm, 0 = nothing rendered)."""
    z = np.asarray(z_mm, dtype=np.float32)
    valid = (z >= min_mm) & (z <= max_mm)
    sigma = (z * z) * (disparity_sigma_px / (fx_px * baseline_mm))
    noisy = z + rng.standard_normal(z.shape, dtype=np.float32) * sigma
    # Depth discontinuities: the max-min over a 3x3 window exceeds the jump.
    zmax = cv2.dilate(z, np.ones((3, 3), np.uint8))
    zmin = cv2.erode(np.where(valid, z, 1e6).astype(np.float32), np.ones((3, 3), np.uint8))
    edge = (zmax - zmin) > edge_jump_mm
    # Ragged borders: widen the edge band by a random 0-2 px.
    wide = cv2.dilate(edge.astype(np.uint8), np.ones((5, 5), np.uint8)).astype(bool)
    edge |= wide & (rng.random(z.shape) < 0.5)
    holes = rng.random(z.shape) < hole_rate
    keep = valid & ~edge & ~holes
    out = np.zeros(z.shape, np.uint16)
    out[keep] = np.clip(np.rint(noisy[keep]), 1, 65535).astype(np.uint16)
    return out
