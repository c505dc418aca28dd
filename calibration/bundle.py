"""Joint refinement of all sensors and board placements: bundle adjustment, robust loss.

Unknowns: each sensor's ``T_sensor_table``, each placement's ``T_table_board`` (the anchor
placement is fixed: it defines the table frame) and, for the webcams, fx, fy, cx, cy, k1, k2,
p1, p2. Residuals are reprojection errors of every detected corner, all at once (vectorised),
with a sparse Jacobian pattern so ``least_squares`` stays fast with hundreds of placements.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass

import numpy as np
from scipy.optimize import least_squares
from scipy.sparse import lil_matrix

from gazetable.calibration.board import BoardSpec, corner_points_mm
from gazetable.calibration.detect import BoardView
from gazetable.calibration.posegraph import ANCHOR_VIEW
from gazetable.core.camera import CameraModel
from gazetable.core.geometry import Pose

logger = logging.getLogger(__name__)

N_INTR = 8  # fx fy cx cy k1 k2 p1 p2 (the full lens, as stored)
# Free lens parameters per model. "radial": square pixels (fx = fy) and no tangential terms, the
# usual webcam assumption; it removes the parameters most correlated with the principal point,
# which otherwise wanders 1-2 % with <= 20 views and drags the camera's rotation with it.
LENS_MODELS = {"full": 8, "radial": 5}


def expand_lens(ip: np.ndarray, model: str) -> np.ndarray:
    """Full (N, 8) fx fy cx cy k1 k2 p1 p2 from a model's free parameters (N, n)."""
    if model == "full":
        return ip
    z = np.zeros(ip.shape[0])
    return np.stack([ip[:, 0], ip[:, 0], ip[:, 1], ip[:, 2], ip[:, 3], ip[:, 4], z, z], axis=1)


def reduce_lens(full: np.ndarray, model: str) -> np.ndarray:
    """A model's free parameters (N, n) from full (N, 8) ones (the start of the refinement)."""
    if model == "full":
        return full
    return np.stack([0.5 * (full[:, 0] + full[:, 1]), full[:, 2], full[:, 3], full[:, 4], full[:, 5]], axis=1)


def rodrigues_batch(rvecs: np.ndarray) -> np.ndarray:
    """Rotation matrices (N, 3, 3) from rotation vectors (N, 3)."""
    theta = np.linalg.norm(rvecs, axis=1)
    small = theta < 1e-12
    k = rvecs / np.where(small, 1.0, theta)[:, None]
    K = np.zeros((rvecs.shape[0], 3, 3))
    K[:, 0, 1], K[:, 0, 2], K[:, 1, 2] = -k[:, 2], k[:, 1], -k[:, 0]
    K[:, 1, 0], K[:, 2, 0], K[:, 2, 1] = k[:, 2], -k[:, 1], k[:, 0]
    s, c = np.sin(theta)[:, None, None], np.cos(theta)[:, None, None]
    return np.eye(3)[None] + s * K + (1 - c) * (K @ K)


@dataclass(slots=True)
class BundleResult:
    """Refined poses and lenses, with per-sensor reprojection RMS before and after."""

    T_table_sensor: dict[str, Pose]
    T_table_board: dict[str, Pose]
    cameras: dict[str, CameraModel]
    rms_before_px: dict[str, float]
    rms_after_px: dict[str, float]
    n_outliers: dict[str, int]


def bundle_adjust(views: list[BoardView], cameras: dict[str, CameraModel], spec: BoardSpec, *,
                  T_table_sensor: dict[str, Pose], T_table_board: dict[str, Pose],
                  refine_intrinsics: set[str] | frozenset[str] = frozenset(), anchor: str = ANCHOR_VIEW,
                  table_points_mm: dict[str, np.ndarray] | None = None, loss: str = "soft_l1",
                  f_scale_px: float = 2.0, max_nfev: int = 200, lens_model: str = "full",
                  aligned_views: set[str] | frozenset[str] = frozenset(), align_sigma_deg: float = 0.15,
                  flat_sigma_mm: float = 0.5,
                  table_edges: dict[str, np.ndarray] | None = None) -> BundleResult:
    """Refine every pose (and the named sensors' lenses) against every detected corner.

    ``table_points_mm`` are depth points (sensor frame, mm) of the table top seen by a depth
    unit: they must lie on z = 0 of the table frame. A board's tilt is poorly measured from far
    away, so the table plane from thousands of depth points fixes the table frame's tilt and
    height far better than the anchor board alone; the anchor still fixes x, y and yaw.
    ``lens_model`` ("full" or "radial", see ``LENS_MODELS``) is what the refined lenses may vary.

    ``aligned_views`` are table placements laid like the anchor (flat, edges parallel to the
    table's, only shifted): a prior ties their rotation to the anchor's (``align_sigma_deg``) and
    their surface to z = 0 (``flat_sigma_mm``). The table frame's yaw then rests on several
    boards spread over the table instead of one board's 24 corners (~0.15 deg at 1 px noise).

    ``table_edges`` maps a depth unit to the direction (its frame) of the table top's edges; the
    anchor is laid parallel to them like the aligned views (``align_sigma_deg``), so the edge must
    run along the table frame's x or y axis. The 1.2 m edges measure that yaw far better than
    the anchor's 24 corners do at 1.3 m.
    """
    if lens_model not in LENS_MODELS:
        raise ValueError(f"bundle_adjust: lens_model {lens_model!r} not one of {sorted(LENS_MODELS)}")
    n_lens = LENS_MODELS[lens_model]
    sensors = sorted(T_table_sensor)
    vids = sorted(v for v in T_table_board if v != anchor)
    s_idx = {s: i for i, s in enumerate(sensors)}
    v_idx = {v: i for i, v in enumerate(vids)}
    intr_list = [s for s in sensors if s in refine_intrinsics]
    i_idx = {s: i for i, s in enumerate(intr_list)}
    use = [v for v in views if v.sensor_id in s_idx and (v.view_id in v_idx or v.view_id == anchor)]
    obj = corner_points_mm(spec)
    X = np.concatenate([obj[v.ids] for v in use])
    uv = np.concatenate([v.corners_px for v in use])
    ps = np.concatenate([np.full(v.n, s_idx[v.sensor_id]) for v in use])
    pv = np.concatenate([np.full(v.n, v_idx.get(v.view_id, -1)) for v in use])  # -1: the anchor
    nS, nV, nI = len(sensors), len(vids), len(intr_list)
    fixed_intr = np.array([[c.fx, c.fy, c.cx, c.cy, *(list(c.dist) + [0.0] * 5)[:5]]
                           for c in (cameras[s] for s in sensors)])
    pi = np.array([i_idx.get(s, -1) for s in sensors])[ps]
    anchor_pose = T_table_board.get(anchor)
    anchor_R = anchor_pose.R if anchor_pose is not None else np.eye(3)
    anchor_t = anchor_pose.t if anchor_pose is not None else np.zeros(3)

    def unpack(x: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        return (x[:6 * nS].reshape(nS, 6), x[6 * nS:6 * (nS + nV)].reshape(nV, 6),
                expand_lens(x[6 * (nS + nV):].reshape(nI, n_lens), lens_model))

    def project(x: np.ndarray) -> np.ndarray:
        sp, vp, ip = unpack(x)
        Rv = rodrigues_batch(vp[:, :3]) if nV else np.zeros((0, 3, 3))
        Rv_all = np.concatenate([Rv, anchor_R[None]])  # index -1 is the anchor
        tv_all = np.concatenate([vp[:, 3:], anchor_t[None]])
        Xt = np.einsum("nij,nj->ni", Rv_all[pv], X) + tv_all[pv]
        Rs = rodrigues_batch(sp[:, :3])
        Xc = np.einsum("nij,nj->ni", Rs[ps], Xt) + sp[ps, 3:]
        z = np.where(np.abs(Xc[:, 2]) < 1e-6, 1e-6, Xc[:, 2])
        xn, yn = Xc[:, 0] / z, Xc[:, 1] / z
        intr = fixed_intr[ps].copy()
        has = pi >= 0
        if nI:
            intr[has, :8] = ip[pi[has]]
        fx, fy, cx, cy, k1, k2, p1, p2, k3 = intr.T
        r2 = xn * xn + yn * yn
        rad = 1 + k1 * r2 + k2 * r2 * r2 + k3 * r2 ** 3
        xd = xn * rad + 2 * p1 * xn * yn + p2 * (r2 + 2 * xn * xn)
        yd = yn * rad + p1 * (r2 + 2 * yn * yn) + 2 * p2 * xn * yn
        return np.stack([fx * xd + cx, fy * yd + cy], axis=1)

    tp = {s: np.asarray(p, dtype=np.float64).reshape(-1, 3) for s, p in (table_points_mm or {}).items() if s in s_idx}
    P = np.concatenate(list(tp.values())) if tp else np.zeros((0, 3))
    pp = np.concatenate([np.full(len(p), s_idx[s]) for s, p in tp.items()]) if tp else np.zeros(0, dtype=int)
    sigma_mm = 1.0

    def plane_dist(x: np.ndarray) -> np.ndarray:
        sp = x[:6 * nS].reshape(nS, 6)
        Rs = rodrigues_batch(sp[:, :3])
        # z of R^T (p - t), the point's height in the table frame
        return np.einsum("ni,ni->n", Rs[pp][:, :, 2], P - sp[pp, 3:])

    ed = {s: np.asarray(d, dtype=np.float64) / np.linalg.norm(d) for s, d in (table_edges or {}).items() if s in s_idx}
    es = np.array([s_idx[s] for s in ed], dtype=int)
    E = np.array(list(ed.values())).reshape(-1, 3)

    def edge_prior(x: np.ndarray) -> np.ndarray:
        Rs = rodrigues_batch(x[:6 * nS].reshape(nS, 6)[es, :3])
        dt = np.einsum("nji,nj->ni", Rs, E)  # the edge in the table frame (R^T d)
        # a*b/(a^2+b^2) = sin(2 theta)/2: the (signed) angle to the nearest of the x and y axes.
        return dt[:, 0] * dt[:, 1] / (dt[:, 0] ** 2 + dt[:, 1] ** 2) / np.radians(align_sigma_deg)

    al = np.array([v_idx[v] for v in sorted(aligned_views) if v in v_idx], dtype=int)
    sigma_rad = np.radians(align_sigma_deg)

    def align_prior(x: np.ndarray) -> np.ndarray:
        vp = x[6 * nS:6 * (nS + nV)].reshape(nV, 6)[al]
        M = rodrigues_batch(vp[:, :3]) @ anchor_R.T  # identity when laid exactly like the anchor
        # Small-angle rotation vector from the skew part (smooth, exact to second order).
        rot = 0.5 * np.stack([M[:, 2, 1] - M[:, 1, 2], M[:, 0, 2] - M[:, 2, 0], M[:, 1, 0] - M[:, 0, 1]], axis=1)
        return np.concatenate([rot / sigma_rad, (vp[:, 5] - anchor_t[2])[:, None] / flat_sigma_mm], axis=1).ravel()

    def residuals(x: np.ndarray) -> np.ndarray:
        parts = [(project(x) - uv).ravel()]
        if P.shape[0]:
            parts.append(plane_dist(x) / sigma_mm)

        if al.size:
            parts.append(align_prior(x))
        if es.size:
            parts.append(edge_prior(x))
        return np.concatenate(parts)

    x0 = np.concatenate([
        np.concatenate([np.r_[T_table_sensor[s].inverse().rvec(), T_table_sensor[s].inverse().t] for s in sensors]),
        np.concatenate([np.r_[T_table_board[v].rvec(), T_table_board[v].t] for v in vids]) if nV else np.zeros(0),
        reduce_lens(fixed_intr[[s_idx[s] for s in intr_list], :8], lens_model).ravel() if nI else np.zeros(0),
    ])
    if P.shape[0]:
        # Depth noise from the data (MAD about each unit's own best plane, independent of the pose),
        # so depth and pixel residuals weigh by their noise.
        mads = []
        for p in tp.values():
            c = np.median(p, axis=0)
            normal = np.linalg.svd(p - c, full_matrices=False)[2][2]
            mads.append(1.4826 * np.median(np.abs((p - c) @ normal)))
        sigma_mm = max(float(np.max(mads)), 0.5)
    n_par = x0.size
    n_res = 2 * X.shape[0] + P.shape[0] + 4 * al.size + es.size
    pattern = lil_matrix((n_res, n_par), dtype=np.int8)
    for k in range(3):
        pattern[n_res - es.size + np.arange(es.size), 6 * es + k] = 1
    prior_rows = 2 * X.shape[0] + P.shape[0] + np.arange(4 * al.size)
    for k in range(6):
        pattern[prior_rows, 6 * nS + 6 * np.repeat(al, 4) + k] = 1
    for k in range(6):
        pattern[2 * X.shape[0] + np.arange(P.shape[0]), 6 * pp + k] = 1
    rows = np.arange(X.shape[0])
    for r2 in (2 * rows, 2 * rows + 1):
        for k in range(6):
            pattern[r2, 6 * ps + k] = 1
        mv = pv >= 0
        for k in range(6):
            pattern[r2[mv], 6 * nS + 6 * pv[mv] + k] = 1
        mi = pi >= 0
        for k in range(n_lens):
            pattern[r2[mi], 6 * (nS + nV) + n_lens * pi[mi] + k] = 1
    n_px = 2 * X.shape[0]
    r0 = residuals(x0)[:n_px].reshape(-1, 2)
    sol = least_squares(residuals, x0, jac_sparsity=pattern, loss=loss, f_scale=f_scale_px, method="trf",
                        x_scale="jac", max_nfev=max_nfev)
    r1 = sol.fun[:n_px].reshape(-1, 2)
    if P.shape[0]:
        logger.info("table plane: %d depth points, sigma %.1f mm, residual median %.2f mm", P.shape[0], sigma_mm,
                    float(np.median(np.abs(sol.fun[n_px:n_px + P.shape[0]]))) * sigma_mm)
    sp, vp, ip = unpack(sol.x)
    out_sensor = {s: Pose.from_rvec(sp[i, :3], sp[i, 3:]).inverse() for s, i in s_idx.items()}
    out_board = {v: Pose.from_rvec(vp[i, :3], vp[i, 3:]) for v, i in v_idx.items()}
    if anchor_pose is not None:
        out_board[anchor] = anchor_pose
    cams = dict(cameras)
    for s, i in i_idx.items():
        c = cameras[s]
        fx, fy, cx, cy, k1, k2, p1, p2 = ip[i]
        cams[s] = CameraModel(c.width, c.height, float(fx), float(fy), float(cx), float(cy),
                              (float(k1), float(k2), float(p1), float(p2), float((list(c.dist) + [0.0] * 5)[4])))
    e0, e1 = np.linalg.norm(r0, axis=1), np.linalg.norm(r1, axis=1)
    before = {s: float(np.sqrt(np.mean(e0[ps == i] ** 2))) for s, i in s_idx.items()}
    after = {s: float(np.sqrt(np.mean(e1[ps == i] ** 2))) for s, i in s_idx.items()}
    outl = {s: int(np.sum(e1[ps == i] > 3 * f_scale_px)) for s, i in s_idx.items()}
    logger.info("bundle adjustment: %d corners, %d unknowns, %d evaluations, pixel RMS %.3f -> %.3f",
                X.shape[0], n_par, sol.nfev, float(np.sqrt(np.mean(r0 ** 2))), float(np.sqrt(np.mean(r1 ** 2))))
    return BundleResult(out_sensor, out_board, cams, before, after, outl)

