"""Seed 000 Table 1 on twin scenes with occluders: ROC-AUC / PR-AUC of the projected heatmap.

Scenes: the observation-level twin's box scene (drivers/twin/observation.py BoxScene): 6 objects
on the table and a tall occluder standing between the child and one of them, ray-cast through
the default rig's two depth units (depth -> the voxel map, erase-before-insert) and its table
camera (colour for saliency, id buffer for scoring). The full renderer's TwinDevice id buffers
(drivers/twin/device.py, truth["id_buffer"]) now exist but are not used here yet; the box
scene's rasterised id buffer stands in for them. Gaze rays: the observation twin at seed 002's noise, toward the
attended object. The project's own gaze stage is not run here (needs rendered faces).

Only map points above the table plane carry attention (the table top is background, as in the
attention stage); with the table kept, full ROC/PR were 0.954/0.342 on --quick. Occlusion at
theta 5 deg with per-point object labels (the box each map point lies in, 10 mm margin; the
stage takes them from its tracked objects), so an object's own faces never shadow it;
``--no-labels`` shows the old self-shadowing.
Variants as in seed 000: Gaze (cone + Gaussian weights), Gaze+occlusion, Gaze+occlusion+saliency.
Score: pixels of the attended object in a camera's id buffer are positives, all other pixels
negatives; ROC-AUC by ranks and PR-AUC as average precision, averaged over rays. Cameras:
``eye`` (seed 000's egocentric scene camera: 320x240, 90 deg, at the child's eye facing
the table centre) and ``table`` (default, as before: the rig's top camera, which also sees the parts of the object
hidden from the child, so occlusion is penalised there for being right); both are printed, the
JSON is for ``--view``.
Paper: ROC 0.889 / 0.917 / 0.920, PR 0.230 / 0.395 / 0.408. Goal: ROC >= 0.95, PR >= 0.55.
"""

from __future__ import annotations

import os

os.environ["DEPTHAI_PROTOCOL"] = "usb"
os.environ["DEPTHAI_TELEMETRY"] = "0"

import argparse  # noqa: E402
import json  # noqa: E402
import time  # noqa: E402

import numpy as np  # noqa: E402

from gazetable.core.camera import CameraModel  # noqa: E402
from gazetable.core.geometry import look_at  # noqa: E402
from gazetable.core.rig import default_rig, load_rig  # noqa: E402
from gazetable.drivers.twin.observation import Box, BoxScene, NoiseModel, ObservationTwin  # noqa: E402
from gazetable.service.attention.heatmap import attention_heatmap  # noqa: E402
from gazetable.service.attention.posterior import GazeErrorModel  # noqa: E402
from gazetable.service.attention.visibility import attended_points  # noqa: E402
from gazetable.service.attention.voxelmap import VoxelMap  # noqa: E402

THETA_DEG = 5.0  # occluder cone half-angle (seed 000's default); objects do not occlude themselves (labels)
TABLE_TOP_MARGIN_MM = 8.0  # map points this close to the table plane carry no attention (as the stage)
PAPER = {"roc": (0.889, 0.917, 0.920), "pr": (0.230, 0.395, 0.408)}
COLOURS = [(30, 30, 220), (220, 60, 30), (40, 200, 40), (30, 200, 230), (200, 40, 200), (230, 230, 40)]


def roc_pr_auc(score: np.ndarray, positive: np.ndarray) -> tuple[float, float]:
    """ROC-AUC (Mann-Whitney with tied ranks) and average precision, vectorised."""
    s = score.ravel().astype(np.float64)
    y = positive.ravel().astype(bool)
    n_pos, n_neg = int(y.sum()), int((~y).sum())
    if n_pos == 0 or n_neg == 0:
        return float("nan"), float("nan")
    order = np.argsort(s, kind="mergesort")
    ranks = np.empty_like(s)
    ss = s[order]
    # average ranks over ties
    starts = np.r_[0, np.flatnonzero(np.diff(ss)) + 1]
    ends = np.r_[starts[1:], ss.size]
    avg = (starts + ends + 1) / 2.0
    ranks[order] = np.repeat(avg, ends - starts)
    roc = (ranks[y].sum() - n_pos * (n_pos + 1) / 2) / (n_pos * n_neg)
    desc = order[::-1]
    yd = y[desc]
    sd = s[desc]
    last = np.r_[np.flatnonzero(np.diff(sd)), sd.size - 1]  # thresholds at distinct scores
    tp = np.cumsum(yd)[last]
    fp = (last + 1) - tp
    prec = tp / np.maximum(tp + fp, 1)
    rec = tp / n_pos
    ap = float(np.sum(np.diff(np.r_[0.0, rec]) * prec))
    return float(roc), ap


def box_labels(pts: np.ndarray, boxes: list[Box], *, margin_mm: float = 10.0) -> np.ndarray:
    """Per map point the index of the box holding it (as the stage's point_labels), else -1."""
    lab = np.full(pts.shape[0], -1, dtype=np.int64)
    for k, b in enumerate(boxes):
        half = np.asarray(b.size_mm) / 2 + margin_mm
        inside = np.all(np.abs(pts - np.asarray(b.centre_mm)) <= half, axis=1) & (lab < 0)
        lab[inside] = k
    return lab


def make_scene(rng: np.random.Generator, eye: np.ndarray) -> tuple[BoxScene, int]:
    boxes = []
    while len(boxes) < 6:
        c = np.r_[rng.uniform(-420, 450), rng.uniform(-330, 330)]
        s = rng.uniform(50, 110, 3)
        if any(np.hypot(*(c - b.centre_mm[:2])) < 130 for b in boxes):
            continue
        boxes.append(Box(len(boxes) + 1, (c[0], c[1], s[2] / 2), tuple(s), COLOURS[len(boxes)]))
    # the occluder: tall and thin, 40 % of the way from the child's eye to a non-attended object
    attended, hidden = (int(i) + 1 for i in rng.choice(6, 2, replace=False))
    p = eye[:2] + 0.45 * (np.array(boxes[hidden - 1].centre_mm[:2]) - eye[:2])
    boxes.append(Box(7, (p[0], p[1], 110.0), (40.0, 90.0, 220.0), (90, 90, 90)))
    return BoxScene(boxes, seed=int(rng.integers(1 << 30))), attended


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="4 scenes per seed, 1 seed (< 60 s)")
    ap.add_argument("--scenario", default="occluders", help="only 'occluders' (box scenes) exists")
    ap.add_argument("--rig", default=None)
    ap.add_argument("--seed", type=int, default=None, help="one seed; default seeds 0-4")
    ap.add_argument("--rays", type=int, default=4, help="noisy rays per scene")
    ap.add_argument("--view", choices=("eye", "table"), default="table", help="camera of the JSON figures")
    ap.add_argument("--theta-deg", type=float, default=THETA_DEG, help="occluder cone half-angle")
    ap.add_argument("--no-labels", action="store_true", help="let objects occlude themselves (old behaviour)")
    a = ap.parse_args()
    if a.scenario != "occluders":
        raise SystemExit(f"--scenario {a.scenario!r}: only 'occluders' is defined")
    rig = load_rig(a.rig) if a.rig else default_rig()
    top, child = rig.sensor("oak_table"), rig.sensor("oak_child")
    seeds = [a.seed] if a.seed is not None else ([0] if a.quick else [0, 1, 2, 3, 4])
    n_scenes = 4 if a.quick else 12
    model = GazeErrorModel()
    res = {(v, k): [] for v in ("eye", "table") for k in ("gaze", "occl", "full")}
    eye_cam = CameraModel.from_fov(320, 240, 90.0)
    t0 = time.perf_counter()
    for seed in seeds:
        rng = np.random.default_rng(seed)
        twin = ObservationTwin(rig, seed=seed, noise=NoiseModel())
        for _ in range(n_scenes):
            scene, attended = make_scene(rng, twin.eye_mm)
            img, depth_top, ids = scene.render(top.camera, top.T_table_sensor, depth_noise_mm=1.5, dropout=0.01)
            _, depth_child, _ = scene.render(child.camera, child.T_table_sensor, depth_noise_mm=1.5, dropout=0.01)
            vm = VoxelMap(voxel_mm=5.0)
            vm.update(depth_child, child.camera, child.T_table_sensor, stride=1, exclude_centre_mm=twin.eye_mm)
            vm.update(depth_top, top.camera, top.T_table_sensor, stride=1, exclude_centre_mm=twin.eye_mm)
            pts = vm.points()
            pts = pts[pts[:, 2] > TABLE_TOP_MARGIN_MM]  # the table top is background, not a target
            box = scene.boxes[attended - 1]
            T_eye = look_at(twin.eye_mm, np.array([100.0, 0.0, 0.0]))
            img_eye, _, ids_eye = scene.render(eye_cam, T_eye)
            views = {"table": (top.camera, top.T_table_sensor, img, ids == attended),
                     "eye": (eye_cam, T_eye, img_eye, ids_eye == attended)}
            labels = None if a.no_labels else box_labels(pts, scene.boxes)
            for _ in range(a.rays):
                ray = twin.gaze_at(np.array(box.centre_mm), 0)
                sh, _ = model.sigma_deg(ray.head_yaw_deg)
                kw = dict(epsilon_deg=20.0, theta_deg=a.theta_deg, sigma_deg=float(sh), gap_mm=2 * vm.voxel_mm,
                          labels=labels)
                o, d = np.array(ray.origin_mm), np.array(ray.direction)
                w_g = attended_points(pts, o, d, occlusion=False, **kw)
                w_o = attended_points(pts, o, d, occlusion=True, **kw)
                for view, (cam, T, im, positive) in views.items():
                    for key, w, sal in (("gaze", w_g, None), ("occl", w_o, None), ("full", w_o, im)):
                        hm = attention_heatmap(pts, w, cam, T, image_bgr=sal)
                        res[(view, key)].append(roc_pr_auc(hm, positive))
    dt = time.perf_counter() - t0
    out = {}
    print(f"{len(res[('eye', 'gaze')])} rays over {len(seeds) * n_scenes} scenes in {dt:.1f} s (seed 002 noise,"
          f" theta {a.theta_deg} deg, labels {'off' if a.no_labels else 'on'})")
    for view, key in res:
        i = ("gaze", "occl", "full").index(key)
        r = np.array(res[(view, key)], dtype=float)
        roc, pr = np.nanmean(r[:, 0]), np.nanmean(r[:, 1])
        if view == a.view:
            out[f"roc_auc_{key}"], out[f"pr_auc_{key}"] = round(float(roc), 4), round(float(pr), 4)
        print(f"  {view:5s} {key:5s} ROC-AUC {roc:.3f} (paper {PAPER['roc'][i]:.3f}, ratio {roc / PAPER['roc'][i]:.2f})"
              f"  PR-AUC {pr:.3f} (paper {PAPER['pr'][i]:.3f}, ratio {pr / PAPER['pr'][i]:.2f})")
    print("  own gaze stage: not run (needs the rendered twin's faces)")
    print(f"goals: ROC-AUC >= 0.95, PR-AUC >= 0.55 (full, {a.view} view)")
    print(json.dumps({k: out[k] for k in ("roc_auc_gaze", "roc_auc_occl", "roc_auc_full",
                                         "pr_auc_gaze", "pr_auc_occl", "pr_auc_full")}))


if __name__ == "__main__":
    main()
