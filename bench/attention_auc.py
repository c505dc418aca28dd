"""Seed 000 Table 1 on twin scenes with occluders: ROC-AUC / PR-AUC of the projected heatmap.

Scenes (``--scenario``):
- ``demo`` (default): the rendered twin (``drivers/twin/world.py`` TwinWorld, scenario file
  ``demo``: four toys and a wall-like occluder hiding one of them from the child). Frames are
  taken at fixation instants on objects (0.3 s into the fixation, no saccade), spread over the
  scenario; per frame both depth units' simulated depth fills a fresh voxel map
  (erase-before-insert), the table camera's colour image gives saliency and its id buffer
  (``truth["id_buffer"]``, id 100 + k for object k) the attended object's pixels. Gaze rays: the
  true gaze (origin between the eyeballs, visual axis) perturbed as the observation-level twin
  does at seed 002's noise (``--rays`` per frame), and beside them the project's own perception
  stages (face -> selector -> gaze, with the anatomical default Eq. 2 parameters: no 9-point
  calibration runs here) on the rendered face frames. Rendering costs CPU, so the set is small
  (``--frames``).
- ``occluders``: the observation twin's ray-cast box scenes (drivers/twin/observation.py
  BoxScene): 6 boxes and a tall occluder 45 % of the way from the child to a non-attended box,
  scored in the table camera and in seed 000's egocentric camera (``eye``: 320x240, 90 deg, at
  the child's eye facing the table centre).

Only map points above the table plane carry attention (the table top is background, as in the
attention stage). Occlusion with per-point object labels (the object box each map point lies in,
10 mm margin; the stage takes them from its tracked objects), so an object's own faces never
shadow it; ``--no-labels`` shows the old self-shadowing.
Variants as in seed 000: Gaze (cone + Gaussian weights), Gaze+occlusion, Gaze+occlusion+saliency
(the heatmap's default saliency, colour contrast); beside them in the same run the previous
wave's full heatmap (spectral residual saliency, floor 0.3) and the first waves' (5 px dilation).
Score: pixels of the attended object in a camera's id buffer are positives, all other pixels
negatives; ROC-AUC by ranks and PR-AUC as average precision, averaged over rays. The table camera
also sees the parts of an object hidden from the child, so occlusion is penalised there for being
right. The JSON is for ``--view`` (default table) and the seed 002 rays.
Paper: ROC 0.889 / 0.917 / 0.920, PR 0.230 / 0.395 / 0.408. Goal: ROC >= 0.95, PR >= 0.55.
"""

from __future__ import annotations

import os

os.environ["DEPTHAI_PROTOCOL"] = "usb"
os.environ["DEPTHAI_TELEMETRY"] = "0"

import argparse  # noqa: E402
import json  # noqa: E402
import time  # noqa: E402
from dataclasses import dataclass  # noqa: E402
from typing import Iterator  # noqa: E402

import numpy as np  # noqa: E402

from gazetable.core.camera import CameraModel  # noqa: E402
from gazetable.core.geometry import Pose, look_at  # noqa: E402
from gazetable.core.rig import default_rig, load_rig  # noqa: E402
from gazetable.core.types import Frame, FrameSet, GazeRay, vec3  # noqa: E402
from gazetable.drivers.twin import ids as twin_ids  # noqa: E402
from gazetable.drivers.twin.observation import Box, BoxScene, NoiseModel, ObservationTwin, perturb  # noqa: E402
from gazetable.service.attention.heatmap import attention_heatmap  # noqa: E402
from gazetable.service.attention.posterior import GazeErrorModel  # noqa: E402
from gazetable.service.attention.visibility import attended_points  # noqa: E402
from gazetable.service.attention.voxelmap import VoxelMap  # noqa: E402

THETA_DEG = 2.0  # occluder cone half-angle: the attention stage's (seed 000 uses 5); objects never occlude themselves
TABLE_TOP_MARGIN_MM = 8.0  # map points this close to the table plane carry no attention (as the stage)
PAPER = {"roc": (0.889, 0.917, 0.920), "pr": (0.230, 0.395, 0.408)}
FACE_CAMS = ("face_right", "face_centre", "face_left")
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


@dataclass
class Sample:
    """One scene for scoring: map points (and labels), rays per source, views to score in."""

    pts: np.ndarray
    labels: np.ndarray | None
    voxel_mm: float
    rays: dict[str, list[GazeRay]]
    views: dict[str, tuple[CameraModel, Pose, np.ndarray, np.ndarray]]  # camera, pose, BGR, positives


def fresh_map(depths: list[tuple[np.ndarray, object]], eye_mm: np.ndarray) -> tuple[np.ndarray, float]:
    """Map points above the table from a fresh voxel map of the given (depth, rig sensor) pairs."""
    vm = VoxelMap(voxel_mm=5.0)
    for depth, sensor in depths:
        vm.update(depth, sensor.camera, sensor.T_table_sensor, stride=1, exclude_centre_mm=eye_mm)
    pts = vm.points()
    return pts[pts[:, 2] > TABLE_TOP_MARGIN_MM], vm.voxel_mm  # the table top is background, not a target


def box_samples(rig, *, seeds: list[int], n_scenes: int, rays: int, use_labels: bool) -> Iterator[Sample]:
    top, child = rig.sensor("oak_table"), rig.sensor("oak_child")
    eye_cam = CameraModel.from_fov(320, 240, 90.0)
    for seed in seeds:
        rng = np.random.default_rng(seed)
        twin = ObservationTwin(rig, seed=seed, noise=NoiseModel())
        for _ in range(n_scenes):
            scene, attended = make_scene(rng, twin.eye_mm)
            img, depth_top, ids = scene.render(top.camera, top.T_table_sensor, depth_noise_mm=1.5, dropout=0.01)
            _, depth_child, _ = scene.render(child.camera, child.T_table_sensor, depth_noise_mm=1.5, dropout=0.01)
            pts, vox = fresh_map([(depth_child, child), (depth_top, top)], twin.eye_mm)
            box = scene.boxes[attended - 1]
            T_eye = look_at(twin.eye_mm, np.array([100.0, 0.0, 0.0]))
            img_eye, _, ids_eye = scene.render(eye_cam, T_eye)
            views = {"table": (top.camera, top.T_table_sensor, img, ids == attended),
                     "eye": (eye_cam, T_eye, img_eye, ids_eye == attended)}
            labels = box_labels(pts, scene.boxes) if use_labels else None
            yield Sample(pts, labels, vox, {"seed002": [twin.gaze_at(np.array(box.centre_mm), 0) for _ in range(rays)]},
                         views)


def fixation_times(world, *, n: int, settle_s: float = 0.3, step_s: float = 0.1) -> list[float]:
    """``n`` scene times spread over the scenario, each inside a settled fixation on an object."""
    objects = {o.object_id for o in world.scenario.objects}
    ok, run, prev = [], 0.0, None
    for t in np.arange(0.0, world.scenario.duration_s, step_s):
        m = world.moment(float(t))
        good = m.present and not m.in_saccade and m.looked_at in objects
        run = run + step_s if good and m.looked_at == prev else 0.0
        prev = m.looked_at if good else None
        if good and run >= settle_s:
            ok.append(float(t))
    if not ok:
        return []
    return [ok[i] for i in np.unique(np.linspace(0, len(ok) - 1, min(n, len(ok))).round().astype(int))]


def rendered_samples(rig, *, scenario: str, seeds: list[int], frames: int, rays: int, use_labels: bool,
                     own: bool) -> Iterator[Sample]:
    """Frames of the rendered twin at fixations on objects (see the module doc)."""
    from gazetable.drivers.twin.world import TwinWorld
    from gazetable.service.perception import build_perception_stages
    from gazetable.service.stage import FrameContext

    noise = NoiseModel()
    top, child = rig.sensor("oak_table"), rig.sensor("oak_child")
    for seed in seeds:
        sensors = ["oak_child", "oak_table"] + (list(FACE_CAMS) if own else [])
        world = TwinWorld(scenario, rig=rig, seed=seed, sensor_ids=sensors, with_ids=True)
        stages = build_perception_stages(rig, face_sensors=list(FACE_CAMS)) if own else ()
        rng = np.random.default_rng(seed + 500)
        index = {o.object_id: o.index for o in world.scenario.objects}
        try:
            for k, t in enumerate(fixation_times(world, n=frames)):
                r = {x.sensor_id: x for x in world.render(t)}
                truth = r["oak_table"].truth
                gaze, looked = truth["gaze"], truth["looked_at"]
                if gaze is None or looked not in index:
                    continue
                positive = np.asarray(truth["id_buffer"]) == twin_ids.OBJECT_BASE + index[looked]
                if not positive.any():
                    continue
                o, d = np.array(gaze["origin_mm"]), np.array(gaze["direction"])
                yaw = float(truth["head"]["yaw_deg"]) if truth["head"] else 0.0
                sh, sv = noise.sigma_deg(yaw)
                dirs = perturb(np.repeat(d[None], rays, axis=0), rng.normal(0, 1, rays) * sh, rng.normal(0, 1, rays) * sv)
                got = {"seed002": [GazeRay(0, vec3(o), vec3(v), 0.9, "observation_twin", "face", head_yaw_deg=yaw)
                                   for v in dirs]}
                if own:
                    t_ns = int(round(t * 1e9))
                    fs = FrameSet(k, t_ns, {s: Frame(s, k, t_ns, r[s].image, r[s].depth_mm, None, t_ns) for s in sensors})
                    ctx = FrameContext(fs, rig)
                    for st in stages:
                        st.process(fs, ctx)
                    got["own"] = [ctx.gaze] if ctx.gaze is not None and ctx.gaze.source == "face" else []
                pts, vox = fresh_map([(r["oak_child"].depth_mm, child), (r["oak_table"].depth_mm, top)], o)
                boxes = [Box(i, tuple(v["centre_mm"]), tuple(v["size_mm"]), (0, 0, 0))
                         for i, v in enumerate(truth["objects"].values())]
                labels = box_labels(pts, boxes) if use_labels else None
                yield Sample(pts, labels, vox, got, {"table": (top.camera, top.T_table_sensor, r["oak_table"].image,
                                                               positive)})
        finally:
            for st in stages:
                st.close()
            world.close()


def score(samples: Iterator[Sample], *, theta_deg: float, model: GazeErrorModel) -> dict[tuple[str, str, str], list]:
    """(ray source, view, variant) -> [(ROC-AUC, PR-AUC) per ray]."""
    res: dict[tuple[str, str, str], list] = {}
    for smp in samples:
        for source, rays in smp.rays.items():
            for ray in rays:
                sh, _ = model.sigma_deg(ray.head_yaw_deg)
                kw = dict(epsilon_deg=20.0, theta_deg=theta_deg, sigma_deg=float(sh), gap_mm=2 * smp.voxel_mm,
                          labels=smp.labels)
                o, d = np.array(ray.origin_mm), np.array(ray.direction)
                w_g = attended_points(smp.pts, o, d, occlusion=False, **kw)
                w_o = attended_points(smp.pts, o, d, occlusion=True, **kw)
                for view, (cam, T, im, positive) in smp.views.items():
                    for key, w, sal in (("gaze", w_g, None), ("occl", w_o, None), ("full", w_o, im)):
                        hm = attention_heatmap(smp.pts, w, cam, T, image_bgr=sal, splat_mm=smp.voxel_mm,
                                               labels=smp.labels)
                        res.setdefault((source, view, key), []).append(roc_pr_auc(hm, positive))
                    # baselines in the same run: the previous wave's heatmap (spectral residual saliency, floor
                    # 0.3) and the first waves' (5 px dilation, point weights, spectral residual, floor 0.3)
                    hm = attention_heatmap(smp.pts, w_o, cam, T, image_bgr=im, splat_mm=smp.voxel_mm,
                                           labels=smp.labels, saliency_method="spectral", saliency_floor=0.3)
                    res.setdefault((source, view, "full_spectral"), []).append(roc_pr_auc(hm, positive))
                    hm = attention_heatmap(smp.pts, w_o, cam, T, image_bgr=im, dilate_px=5, saliency_method="spectral",
                                           saliency_floor=0.3)
                    res.setdefault((source, view, "full_old"), []).append(roc_pr_auc(hm, positive))
    return res


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="fewer frames / scenes, 1 seed (< 60 s)")
    ap.add_argument("--scenario", default="demo", help="a rendered twin scenario (default demo) or 'occluders'")
    ap.add_argument("--rig", default=None)
    ap.add_argument("--seed", type=int, default=None, help="one seed; default seed 0 (demo) or seeds 0-4")
    ap.add_argument("--rays", type=int, default=4, help="noisy seed 002 rays per scene")
    ap.add_argument("--frames", type=int, default=30, help="rendered frames per seed (--quick: 12)")
    ap.add_argument("--no-own", action="store_true", help="skip the project's own gaze stage (rendered scenes)")
    ap.add_argument("--view", choices=("eye", "table"), default="table", help="camera of the JSON figures")
    ap.add_argument("--theta-deg", type=float, default=THETA_DEG, help="occluder cone half-angle")
    ap.add_argument("--no-labels", action="store_true", help="let objects occlude themselves (old behaviour)")
    a = ap.parse_args()
    rig = load_rig(a.rig) if a.rig else default_rig()
    boxes = a.scenario == "occluders"
    seeds = [a.seed] if a.seed is not None else ([0] if a.quick or not boxes else [0, 1, 2, 3, 4])
    if boxes:
        samples = box_samples(rig, seeds=seeds, n_scenes=4 if a.quick else 12, rays=a.rays, use_labels=not a.no_labels)
    else:
        samples = rendered_samples(rig, scenario=a.scenario, seeds=seeds, frames=12 if a.quick else a.frames,
                                   rays=a.rays, use_labels=not a.no_labels, own=not a.no_own)
    t0, c0 = time.perf_counter(), time.process_time()
    res = score(samples, theta_deg=a.theta_deg, model=GazeErrorModel())
    dt, dc = time.perf_counter() - t0, time.process_time() - c0
    n = len(res.get(("seed002", "table", "gaze"), []))
    print(f"{a.scenario}: {n} seed 002 rays, seeds {seeds}, in {dt:.1f} s wall / {dc:.1f} s CPU (load"
          f" {os.getloadavg()[0]:.1f}); theta {a.theta_deg} deg, labels {'off' if a.no_labels else 'on'}")
    out = {}
    for (source, view, key), rows in sorted(res.items()):
        i = {"gaze": 0, "occl": 1, "full": 2, "full_spectral": 2, "full_old": 2}[key]
        r = np.array(rows, dtype=float)
        roc, pr = np.nanmean(r[:, 0]), np.nanmean(r[:, 1])
        if source == "seed002" and view == a.view and key in ("gaze", "occl", "full"):
            out[f"roc_auc_{key}"], out[f"pr_auc_{key}"] = round(float(roc), 4), round(float(pr), 4)
        print(f"  {source:7s} {view:5s} {key:8s} ({len(r):3d} rays) ROC-AUC {roc:.3f} (paper {PAPER['roc'][i]:.3f},"
              f" ratio {roc / PAPER['roc'][i]:.2f})  PR-AUC {pr:.3f} (paper {PAPER['pr'][i]:.3f},"
              f" ratio {pr / PAPER['pr'][i]:.2f})")
    for source, view in sorted({(s_, v_) for s_, v_, _ in res}):
        new, spec, old = (np.nanmean(np.array(res[(source, view, k)], dtype=float)[:, 1])
                          for k in ("full", "full_spectral", "full_old"))
        print(f"  {source} {view}: full PR-AUC {new:.3f} (colour-contrast saliency) vs spectral residual saliency (floor 0.3)"
              f" {spec:.3f} (ratio {new / max(spec, 1e-9):.2f}) and the first heatmap (5 px dilation, point weights,"
              f" spectral residual) {old:.3f} (ratio {new / max(old, 1e-9):.2f})")
    print(f"goals: ROC-AUC >= 0.95, PR-AUC >= 0.55 (full, {a.view} view, seed 002 rays)")
    print(json.dumps({k: out.get(k) for k in ("roc_auc_gaze", "roc_auc_occl", "roc_auc_full",
                                              "pr_auc_gaze", "pr_auc_occl", "pr_auc_full")}))


if __name__ == "__main__":
    main()
