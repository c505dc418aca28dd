"""The observation-level twin (issue 3 item 8): GazeRays and object lists, no rendering.

For attention benchmarks at scale. The child looks at a known target; the emitted ray is the
true eye-to-target direction perturbed by a Gaussian gaze error whose sigma is 1.25 x the mean
absolute error of seed 002's Table II at the current head yaw (4.21/5.49/8.28 deg horizontal,
5.90/8.72/13.48 vertical at yaw 0/15/30, extrapolated linearly beyond), or any measured table
loaded with :meth:`NoiseModel.from_json`. The same table lives in the attention service
(``service/attention/posterior.py``); a test keeps the two equal, since drivers may not import
service code.
"""

from __future__ import annotations

import json
import logging
import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from gazetable.core.camera import CameraModel
from gazetable.core.geometry import Pose, normalize
from gazetable.core.rig import Rig
from gazetable.core.types import GazeRay, TableObject, vec3

logger = logging.getLogger(__name__)


@dataclass(frozen=True, slots=True)
class NoiseModel:
    """Gaze error per head yaw: sigma = ``sigma_per_mae`` x MAE (linear in |yaw|, extrapolated)."""

    yaw_deg: tuple[float, ...] = (0.0, 15.0, 30.0)
    mae_h_deg: tuple[float, ...] = (4.21, 5.49, 8.28)
    mae_v_deg: tuple[float, ...] = (5.90, 8.72, 13.48)
    sigma_per_mae: float = 1.25
    name: str = "seed002"

    @staticmethod
    def from_json(path: str | Path) -> "NoiseModel":
        """A measured model: {"yaw_deg": [...], "mae_h_deg": [...], "mae_v_deg": [...]}."""
        p = Path(path)
        try:
            d = json.loads(p.read_text(encoding="utf-8"))
        except (OSError, json.JSONDecodeError) as exc:
            raise ValueError(f"{p}: cannot read noise model: {exc}") from None
        try:
            yaw = tuple(float(x) for x in d["yaw_deg"])
            mh = tuple(float(x) for x in d["mae_h_deg"])
            mv = tuple(float(x) for x in d["mae_v_deg"])
        except (KeyError, TypeError, ValueError) as exc:
            raise ValueError(f"{p}: field {exc} missing or not a list of numbers") from None
        if not (len(yaw) == len(mh) == len(mv) >= 2) or any(np.diff(yaw) <= 0):
            raise ValueError(f"{p}: yaw_deg must increase and match mae_h_deg/mae_v_deg in length (>= 2)")
        return NoiseModel(yaw, mh, mv, float(d.get("sigma_per_mae", 1.25)), str(d.get("name", p.stem)))

    def sigma_deg(self, head_yaw_deg: np.ndarray | float) -> tuple[np.ndarray, np.ndarray]:
        y = np.abs(np.asarray(head_yaw_deg, dtype=np.float64))
        return self.sigma_per_mae * _lin(y, self.yaw_deg, self.mae_h_deg), \
            self.sigma_per_mae * _lin(y, self.yaw_deg, self.mae_v_deg)


def _lin(x: np.ndarray, xs: tuple[float, ...], ys: tuple[float, ...]) -> np.ndarray:
    xs_a, ys_a = np.asarray(xs), np.asarray(ys)
    slope = (ys_a[-1] - ys_a[-2]) / (xs_a[-1] - xs_a[-2])
    return np.where(x <= xs_a[-1], np.interp(x, xs_a, ys_a), ys_a[-1] + slope * (x - xs_a[-1]))


def perturb(directions: np.ndarray, dyaw_deg: np.ndarray, dpitch_deg: np.ndarray) -> np.ndarray:
    """Rotate unit directions (N, 3) by yaw (about z) and pitch offsets, vectorised."""
    d = normalize(np.asarray(directions, dtype=np.float64).reshape(-1, 3))
    yaw = np.arctan2(d[:, 1], d[:, 0]) + np.radians(dyaw_deg)
    pit = np.clip(np.arcsin(np.clip(d[:, 2], -1, 1)) + np.radians(dpitch_deg), -math.pi / 2, math.pi / 2)
    return np.stack([np.cos(pit) * np.cos(yaw), np.cos(pit) * np.sin(yaw), np.sin(pit)], axis=1)


class ObservationTwin:
    """Emits noisy GazeRays toward true targets and object lists, deterministic from ``seed``."""

    def __init__(self, rig: Rig, *, seed: int = 0, noise: NoiseModel | None = None,
                 forward_yaw_deg: float = 0.0) -> None:
        self.rig = rig
        self.eye_mm = np.asarray(rig.child_eye_mm, dtype=np.float64)
        self.noise = noise or NoiseModel()
        self.rng = np.random.default_rng(seed)
        self.forward_yaw_deg = forward_yaw_deg

    def head_yaw_deg(self, targets_mm: np.ndarray) -> np.ndarray:
        """The head turns toward the target: yaw from the child's forward axis (+x)."""
        v = np.asarray(targets_mm, dtype=np.float64).reshape(-1, 3) - self.eye_mm
        return np.degrees(np.arctan2(v[:, 1], v[:, 0])) - self.forward_yaw_deg

    def noisy_directions(self, targets_mm: np.ndarray, *, head_yaw_deg: np.ndarray | None = None) -> np.ndarray:
        """Vectorised: one noisy unit gaze direction (N, 3) per true target point."""
        tg = np.asarray(targets_mm, dtype=np.float64).reshape(-1, 3)
        yaw = self.head_yaw_deg(tg) if head_yaw_deg is None else np.broadcast_to(head_yaw_deg, (tg.shape[0],))
        sh, sv = self.noise.sigma_deg(yaw)
        n = tg.shape[0]
        return perturb(tg - self.eye_mm, self.rng.normal(0.0, 1.0, n) * sh, self.rng.normal(0.0, 1.0, n) * sv)

    def gaze_at(self, target_mm: np.ndarray, t_ns: int, *, head_yaw_deg: float | None = None,
                confidence: float = 0.9) -> GazeRay:
        """One GazeRay from the eye toward ``target_mm`` with the model's error."""
        yaw = float(self.head_yaw_deg(target_mm)[0]) if head_yaw_deg is None else float(head_yaw_deg)
        d = self.noisy_directions(target_mm, head_yaw_deg=np.array([yaw]))[0]
        return GazeRay(t_ns, vec3(self.eye_mm), vec3(d), confidence, "observation_twin", "face",
                       head_direction=vec3(normalize(np.asarray(target_mm, dtype=np.float64) - self.eye_mm)),
                       head_yaw_deg=yaw)

    def layout(self, n: int, *, spacing_mm: float = 100.0, distance_mm: float = 500.0,
               sizes_mm: np.ndarray | None = None, uvs: np.ndarray | None = None, t_ns: int = 0) -> list[TableObject]:
        """``n`` objects on the table, ``spacing_mm`` apart on an arc ``distance_mm`` from the eyes."""
        h = float(self.eye_mm[2])
        reach = math.sqrt(max(distance_mm ** 2 - h ** 2, 1.0))
        cols = int(math.ceil(n / 2))
        objs = []
        sizes = sizes_mm if sizes_mm is not None else self.rng.uniform(40, 160, n)
        uv = uvs if uvs is not None else self.rng.uniform(-0.3, 0.3, (n, 2))
        for i in range(n):  # a layout of ten objects, once per trial
            row, col = divmod(i, cols)
            r = reach + (row - 0.5) * spacing_mm
            ang = (col - (cols - 1) / 2) * spacing_mm / r
            x = self.eye_mm[0] + r * math.cos(ang)
            y = self.eye_mm[1] + r * math.sin(ang)
            s = float(sizes[i])
            objs.append(TableObject(f"obj{i + 1}", f"object {i + 1}", (x, y, s / 2), (s, s, s),
                                    (float(uv[i, 0]), float(uv[i, 1])), s * math.sqrt(3), t_ns))
        return objs


@dataclass(frozen=True, slots=True)
class Box:
    """An axis-aligned box standing on the table (table frame, mm), with colour and id."""

    object_id: int
    centre_mm: tuple[float, float, float]
    size_mm: tuple[float, float, float]
    bgr: tuple[int, int, int]


class BoxScene:
    """A table top with boxes, ray-cast per pixel (numpy, vectorised): colour, depth, id buffer.

    The lightweight scene of the observation-level twin, for attention benchmarks and tests
    that need depth and an id buffer without the full renderer. Id 0 is the table, -1 nothing.
    """

    def __init__(self, boxes: list[Box], *, table_size_mm: tuple[float, float] = (1200.0, 800.0),
                 table_bgr: tuple[int, int, int] = (150, 160, 170), seed: int = 0) -> None:
        self.boxes = boxes
        self.table_size_mm = table_size_mm
        self.table_bgr = table_bgr
        self.rng = np.random.default_rng(seed)

    def render(self, camera: CameraModel, T_table_cam: Pose, *, depth_noise_mm: float = 0.0,
               dropout: float = 0.0) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(BGR uint8 HxWx3, depth uint16 mm HxW (0 invalid), ids int32 HxW) for one camera."""
        h, w = camera.height, camera.width
        vs, us = np.mgrid[0:h, 0:w]
        uv = np.stack([us.ravel(), vs.ravel()], axis=1).astype(np.float64)
        rays_cam = camera.pixel_rays(uv)
        rays = T_table_cam.rotate(rays_cam)
        o = np.asarray(T_table_cam.t, dtype=np.float64)
        best = np.full(rays.shape[0], np.inf)
        ids = np.full(rays.shape[0], -1, dtype=np.int32)
        with np.errstate(divide="ignore", invalid="ignore"):
            t_tab = -o[2] / rays[:, 2]
            hit = o[None, :2] + t_tab[:, None] * rays[:, :2]
            on = (t_tab > 0) & (np.abs(hit[:, 0]) <= self.table_size_mm[0] / 2) & (np.abs(hit[:, 1]) <= self.table_size_mm[1] / 2)
            best[on], ids[on] = t_tab[on], 0
            if self.boxes:
                c = np.array([b.centre_mm for b in self.boxes])
                s = np.array([b.size_mm for b in self.boxes])
                lo, hi = c - s / 2, c + s / 2
                inv = 1.0 / rays  # slab method, all rays x all boxes at once
                t1 = (lo[None] - o) * inv[:, None]
                t2 = (hi[None] - o) * inv[:, None]
                tn = np.nanmax(np.minimum(t1, t2), axis=2)
                tf = np.nanmin(np.maximum(t1, t2), axis=2)
                ok = (tf >= tn) & (tn > 0)
                tn = np.where(ok, tn, np.inf)
                k = np.argmin(tn, axis=1)
                tk = tn[np.arange(tn.shape[0]), k]
                closer = tk < best
                best[closer] = tk[closer]
                ids[closer] = np.array([b.object_id for b in self.boxes], dtype=np.int32)[k[closer]]
        z = np.where(np.isfinite(best), best * rays_cam[:, 2], 0.0)
        if depth_noise_mm > 0:
            z = z + self.rng.normal(0.0, depth_noise_mm, z.shape) * (z > 0)
        if dropout > 0:
            z[self.rng.random(z.shape) < dropout] = 0.0
        palette = np.array([self.table_bgr] + [b.bgr for b in self.boxes] + [(40, 40, 40)], dtype=np.uint8)
        idx_map = {0: 0, -1: len(palette) - 1} | {b.object_id: i + 1 for i, b in enumerate(self.boxes)}
        lut_keys = np.array(list(idx_map.keys()))
        lut_vals = np.array(list(idx_map.values()))
        order = np.argsort(lut_keys)
        col_idx = lut_vals[order][np.searchsorted(lut_keys[order], ids)]
        img = palette[col_idx].reshape(h, w, 3)
        depth = np.clip(np.round(z), 0, 65535).astype(np.uint16).reshape(h, w)
        return img, depth, ids.reshape(h, w)
