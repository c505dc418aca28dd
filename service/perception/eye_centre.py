"""Seed 002 Eq. (1): convolution-based integer-differential eye-centre (iris centre) localisation.

    I_r = K_r * I,   I'_{r+1} = K'_{r+1} * I,   D_r = I'_{r+1} / I_r,   argmax_(r, x, y) D_r

``K_r`` is a circle of radius r with a weight at its centre, ``K'_{r+1}`` the ring of radius
r+1 without it; arc weights are equal and sum to 1; the arcs of 36 deg at the top and bottom
are left out (eyelids cover them). The dark iris boundary and pupil make I_r small while the
bright sclera just outside makes I'_{r+1} large, so D_r peaks at the iris centre and radius.

The eye region is warped (rotation + scale) so the corner line is horizontal at a fixed number
of pixels; the kernels for all radii are built once per patch size and the responses stacked
into one (R, H, W) array for a single argmax.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass
from functools import lru_cache

import cv2
import numpy as np
import scipy.fft as sfft

logger = logging.getLogger(__name__)

PATCH_EYE_WIDTH_PX = 48  # corner-to-corner distance in the normalised patch
ARC_GAP_DEG = 36.0


@dataclass(frozen=True, slots=True)
class EyeCentreResult:
    """The iris centre in image pixels, its radius in image pixels, and the peak ratio."""

    centre_px: np.ndarray
    radius_px: float
    score: float


@lru_cache(maxsize=64)
def circle_kernel(radius: int, *, centre_weight: float, gap_deg: float = ARC_GAP_DEG) -> np.ndarray:
    """A (2r+1)^2 mask: unit-sum circle of radius r without top/bottom arcs, plus a centre weight.

    Pixels whose distance from the centre rounds to r form the circle; those within gap/2 of
    straight up or down are left out.
    """
    if radius < 1:
        raise ValueError(f"radius must be >= 1, got {radius}")
    r = int(radius)
    yy, xx = np.mgrid[-r:r + 1, -r:r + 1].astype(np.float64)
    dist = np.hypot(xx, yy)
    ring = np.abs(dist - r) < 0.5
    # Angle from the vertical axis: 0 at top/bottom. Leave out |angle| < gap/2.
    from_vertical = np.degrees(np.arctan2(np.abs(xx), np.abs(yy)))
    ring &= from_vertical >= gap_deg / 2.0
    k = ring.astype(np.float64)
    k /= k.sum()
    if centre_weight:
        # The centre weight sits on a small Gaussian blob (sigma r/4, total = centre_weight) rather
        # than one pixel, so sensor noise inside the pupil does not decide the argmax.
        sigma = max(0.7, r / 4.0)
        blob = np.exp(-(xx ** 2 + yy ** 2) / (2 * sigma ** 2))
        blob[dist > 2.5 * sigma] = 0.0
        k += centre_weight * blob / blob.sum()
    return k.astype(np.float32)


_TILE = 11  # OpenCV convolves kernels up to 11x11 directly; larger ones go through a slow DFT


@lru_cache(maxsize=128)
def _kernel_tiles(radius: int, centre_weight: float) -> tuple[tuple[int, int, np.ndarray], ...]:
    """The non-zero <= 11x11 tiles (offset y, offset x, tile) of a circle kernel."""
    k = circle_kernel(radius, centre_weight=centre_weight)
    out = []
    for oy in range(0, k.shape[0], _TILE):
        for ox in range(0, k.shape[1], _TILE):
            t = k[oy:oy + _TILE, ox:ox + _TILE]
            if np.any(t):
                out.append((oy, ox, np.ascontiguousarray(t)))
    return tuple(out)


def convolve_kernel(img: np.ndarray, radius: int, *, centre_weight: float) -> np.ndarray:
    """``cv2.filter2D(img, K)`` (replicated border) computed as a sum of small-tile filter2D calls.

    With the image padded by the kernel radius, the tile at offset (oy, ox) convolved with
    anchor (0, 0) and cropped at (oy, ox) is exactly that tile's share of the full convolution.
    """
    h, w = img.shape
    r = int(radius)
    padded = cv2.copyMakeBorder(img, r, r + _TILE, r, r + _TILE, cv2.BORDER_REPLICATE)
    acc = np.zeros((h, w), dtype=np.float32)
    for oy, ox, t in _kernel_tiles(r, float(centre_weight)):
        part = cv2.filter2D(padded, cv2.CV_32F, t, anchor=(0, 0), borderType=cv2.BORDER_REPLICATE)
        acc += part[oy:oy + h, ox:ox + w]
    return acc


@lru_cache(maxsize=32)
def _kernel_spectra(shape: tuple[int, int], radii: tuple[int, ...], centre_weight: float
                    ) -> tuple[tuple[int, int], np.ndarray, np.ndarray]:
    """FFT size, rfft2 of (K_r, K'_{r+1}) per radius stacked (2R, N, M/2+1), valid-centre mask (R, H, W).

    Each kernel is flipped (filter2D correlates) and placed with its centre at (0, 0), wrapping
    round, so a circular convolution of the unpadded patch is centred like filter2D.
    """
    h, w = shape
    size = (sfft.next_fast_len(h, real=True), sfft.next_fast_len(w, real=True))
    stack = np.zeros((2 * len(radii), *size), dtype=np.float64)
    valid = np.zeros((len(radii), h, w), dtype=bool)
    for i, r in enumerate(radii):
        for j, (rr, cw) in enumerate(((r, centre_weight), (r + 1, 0.0))):
            # The float32 kernel itself (as filter2D got it), so the weights are the same numbers.
            k = circle_kernel(rr, centre_weight=cw).astype(np.float64)[::-1, ::-1]
            offs = np.arange(-rr, rr + 1)
            np.add.at(stack[2 * i + j], np.ix_(offs % size[0], offs % size[1]), k)
        m = r + 1
        valid[i, m:h - m, m:w - m] = True
    spectra = sfft.rfft2(stack, axes=(-2, -1))
    spectra.setflags(write=False)  # shared by every caller through the cache
    valid.setflags(write=False)
    return size, spectra, valid


def _stack_responses(gray: np.ndarray, radii: np.ndarray, centre_weight: float) -> np.ndarray:
    """D_r for every radius, (R, H, W) float32; border positions where the ring leaves the patch are 0.

    One rfft2 of the patch times the cached kernel spectra and one batched irfft2 (float64) replace
    ~120 small filter2D calls (~8x less CPU). The circular wrap-around never reaches a valid
    position (its ring lies inside the patch), so no border padding is needed there; equality with
    ``_responses_reference`` (same argmax, D within 1e-6) is in tests/unit/test_eye_centre_fast.py.
    """
    img = gray.astype(np.float64) + 1.0  # keeps I_r > 0 on black pixels
    h, w = img.shape
    size, spectra, valid = _kernel_spectra((h, w), tuple(int(r) for r in radii), float(centre_weight))
    conv = sfft.irfft2(sfft.rfft2(img, s=size) * spectra, s=size, axes=(-2, -1))[:, :h, :w]
    out = np.zeros(valid.shape, dtype=np.float64)
    np.divide(conv[1::2], conv[0::2], out=out, where=valid)  # I'_{r+1} / I_r
    return out.astype(np.float32)


def _responses_reference(gray: np.ndarray, radii: np.ndarray, centre_weight: float) -> np.ndarray:
    """The former filter2D loop of ``_stack_responses``: only the reference of its test and speed bench."""
    img = gray.astype(np.float32) + 1.0  # keeps I_r > 0 on black pixels
    h, w = img.shape
    out = np.zeros((radii.size, h, w), dtype=np.float32)
    for i, r in enumerate(radii):  # a filter2D pair per radius (a handful); the rest is array maths
        inner = convolve_kernel(img, int(r), centre_weight=centre_weight)
        outer = convolve_kernel(img, int(r) + 1, centre_weight=0.0)
        m = int(r) + 1
        d = outer / inner
        out[i, m:h - m, m:w - m] = d[m:h - m, m:w - m]
    return out


# The centre weight against the unit-sum arc: measured on twin eyes (seeds 0-1, yaw 0/30), the
# median error e fell from 0.029 (one centre pixel, weight 0.5) to 0.0074 (blob, weight 4): the
# dark pupil pins the centre where the arcs alone drift toward the side with more sclera.
DEFAULT_CENTRE_WEIGHT = 4.0


def localise_in_patch(gray: np.ndarray, *, r_min: int, r_max: int, centre_weight: float = DEFAULT_CENTRE_WEIGHT,
                      valid_mask: np.ndarray | None = None) -> tuple[float, float, int, float] | None:
    """Eq. (1) on a grey patch: (x, y, r, D) of the argmax, with a sub-pixel parabola refine."""
    if gray.ndim != 2 or min(gray.shape) < 2 * r_min + 3 or r_max < r_min or r_min < 1:
        return None
    r_max = min(r_max, (min(gray.shape) - 3) // 2)
    radii = np.arange(r_min, r_max + 1)
    if radii.size == 0:
        return None
    D = _stack_responses(gray, radii, centre_weight)
    if valid_mask is not None:
        D *= valid_mask[None].astype(np.float32)
    k = int(np.argmax(D))
    ri, y, x = np.unravel_index(k, D.shape)
    best = float(D[ri, y, x])
    if not np.isfinite(best) or best <= 0:
        return None
    plane = D[ri]
    fx, fy = float(x), float(y)
    if 0 < x < plane.shape[1] - 1:  # parabola through the neighbours for sub-pixel position
        a, b, c = plane[y, x - 1], plane[y, x], plane[y, x + 1]
        den = a - 2 * b + c
        if den < 0:
            fx += float(np.clip(0.5 * (a - c) / den, -0.5, 0.5))
    if 0 < y < plane.shape[0] - 1:
        a, b, c = plane[y - 1, x], plane[y, x], plane[y + 1, x]
        den = a - 2 * b + c
        if den < 0:
            fy += float(np.clip(0.5 * (a - c) / den, -0.5, 0.5))
    return fx, fy, int(radii[ri]), best


def localise_eye_centre(gray_image: np.ndarray, nasal_px: np.ndarray, temporal_px: np.ndarray, *,
                        lids_px: np.ndarray | None = None, centre_weight: float = DEFAULT_CENTRE_WEIGHT,
                        iris_to_width: tuple[float, float] = (0.14, 0.30)) -> EyeCentreResult | None:
    """The iris centre of one eye in full-image pixels, from its corners (and lids, if any).

    The patch spans 1.3 eye widths along the corner line and 0.8 across it, sampled so the eye
    is ``PATCH_EYE_WIDTH_PX`` wide (upsampling small eyes keeps the integer search fine).
    Radii cover ``iris_to_width`` x eye width (iris 11.7 mm in a ~28 mm eye is ~0.21).
    When lids are given, centres are searched only between them.
    """
    n = np.asarray(nasal_px, dtype=np.float64).reshape(2)
    t = np.asarray(temporal_px, dtype=np.float64).reshape(2)
    if not (np.all(np.isfinite(n)) and np.all(np.isfinite(t))):
        return None
    axis = t - n
    L = float(np.hypot(*axis))
    if L < 4.0:  # a few pixels of eye hold no iris to find
        return None
    scale = PATCH_EYE_WIDTH_PX / L
    pw, ph = int(round(1.3 * PATCH_EYE_WIDTH_PX)), int(round(0.8 * PATCH_EYE_WIDTH_PX))
    ang = np.degrees(np.arctan2(axis[1], axis[0]))
    if axis[0] < 0:  # keep the patch upright for the mirrored eye
        ang -= 180.0
    c = 0.5 * (n + t)
    M = cv2.getRotationMatrix2D((float(c[0]), float(c[1])), float(ang), float(scale))
    M[:, 2] += np.array([pw / 2.0, ph / 2.0]) - c
    patch = cv2.warpAffine(gray_image, M, (pw, ph), flags=cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)
    patch = cv2.GaussianBlur(patch, (3, 3), 0)
    mask = None
    if lids_px is not None and np.all(np.isfinite(lids_px)):
        lids = cv2.transform(np.asarray(lids_px, dtype=np.float64).reshape(-1, 1, 2), M).reshape(-1, 2)
        top, bottom = float(lids[:, 1].min()), float(lids[:, 1].max())
        mask = np.zeros((ph, pw), dtype=bool)
        y0 = int(np.floor(top - 2))
        y1 = int(np.ceil(bottom + 2)) + 1
        mask[max(0, y0):min(ph, y1), :] = True
        if not mask.any():
            mask = None
    r_lo = max(2, int(np.floor(iris_to_width[0] * PATCH_EYE_WIDTH_PX)))
    r_hi = max(r_lo, int(np.ceil(iris_to_width[1] * PATCH_EYE_WIDTH_PX)))
    found = localise_in_patch(patch, r_min=r_lo, r_max=r_hi, centre_weight=centre_weight, valid_mask=mask)
    if found is None:
        return None
    x, y, r, score = found
    Minv = cv2.invertAffineTransform(M)
    pt = cv2.transform(np.array([[[x, y]]], dtype=np.float64), Minv).reshape(2)
    return EyeCentreResult(pt, r / scale, score)
