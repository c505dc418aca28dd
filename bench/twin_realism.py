"""Twin realism as MediaPipe's face landmarker sees it, per head yaw 0/15/30/45/60 deg.

Stimulus: the scenario's room and objects (default ``yaw_sweep``), with the child's head held
at each yaw (toward the child's left, seen by ``face_centre``) while the eyes look at a 3x3-ish
grid in the head (+-15 deg horizontally, +-12 vertically). Per yaw: detection rate, head-yaw
error of the landmarker's facial transformation vs the truth, iris-landmark error vs the
rendered pupil centre (px and share of inter-ocular distance), and, over yaw <= 15, the iris
response to horizontal and vertical gaze (gain in eye widths per degree and correlation).
The landmarker sees the whole 1280x720 frame; detection on the frame's central square (a face
tracker's region of interest) is printed as well. The yaws are camera-relative already (the head
against face_centre, the one camera rendered). Beside the tuning face: the held-out face
(``--identity``, never tuned on) and, without ``--quick``, the head at the other depth reliefs
(``--reliefs``), with the spread of the yaw-30 head-yaw error over the reliefs.
Baseline (same process): a flat photo card (the same head with no relief) at yaw 30/45.
Goals: >= 95 % detection at 45 deg, head-yaw error <= 3 deg at 30, vertical correlation >= 0.8.
Last line: JSON with keys detect_rate_yaw30, detect_rate_yaw45, head_yaw_err_deg_yaw30,
iris_err_px_yaw0, horizontal_gaze_corr, vertical_gaze_corr.
"""

from __future__ import annotations

import os

os.environ["DEPTHAI_PROTOCOL"] = "usb"
os.environ["DEPTHAI_TELEMETRY"] = "0"

import argparse  # noqa: E402
import json  # noqa: E402
from dataclasses import replace  # noqa: E402

import numpy as np  # noqa: E402

from gazetable.core.geometry import yaw_pitch_deg  # noqa: E402
from gazetable.core.rig import default_rig, load_rig  # noqa: E402
from gazetable.drivers.twin.head import DEPTH_GAIN, HELD_OUT_IDENTITY  # noqa: E402
from gazetable.drivers.twin.realism import FaceProbe, truth_yaw_pitch_deg  # noqa: E402
from gazetable.drivers.twin.scenario import Fixation, load_scenario  # noqa: E402
from gazetable.drivers.twin.world import TwinWorld  # noqa: E402

YAWS = (0, 15, 30, 45, 60)
GAZES = ((0, 0), (-15, 0), (15, 0), (-7, 0), (7, 0), (0, -12), (0, 12), (0, -6), (0, 6))
CORNERS = {"right": (33, 133), "left": (362, 263)}  # (person's right side, person's left side)
HOLD_S = 0.6
RELIEFS = (1.0, DEPTH_GAIN, 1.6)


def stimulus(base, yaws, gazes):
    script = tuple(Fixation("ahead", HOLD_S, head_yaw_deg=float(y), head_pitch_deg=0.0, eye_yaw_deg=float(gy),
                            eye_pitch_deg=float(gp)) for y in yaws for gy, gp in gazes)
    n = len(script)
    return replace(base, name=f"{base.name}+realism", script=script, events=(), duration_s=n * HOLD_S + 1.0,
                   blink_rate_per_min=0.0), n


def run(world: TwinWorld, probe: FaceProbe, n: int, rig) -> list[dict]:
    rows = []
    T_cam = rig.sensor("face_centre").T_table_sensor
    for k in range(n):
        r = world.render(k * HOLD_S + HOLD_S - 0.1)[0]  # the head and eyes have settled
        tr = r.truth
        R = np.array(tr["head"]["R"])
        yaw_t, _ = truth_yaw_pitch_deg(R, T_cam)
        eye_dir = {e: R.T @ np.array(tr["eyes"][e]["optical_axis"]) for e in ("left", "right")}
        gy, gp = (float(np.mean([yaw_pitch_deg(eye_dir[e])[i] for e in eye_dir])) for i in (0, 1))
        row = {"yaw": yaw_t, "gaze_yaw": gy, "gaze_pitch": gp, "detected": False}
        res = probe.detect(r.image)
        row["detected_crop"] = res is not None or probe.detect(r.image, centre_crop=True) is not None
        if res is not None:
            pup = {e: np.array(tr["camera"]["pupil_px"][e]) for e in ("left", "right")}
            iod = float(np.linalg.norm(pup["left"] - pup["right"]))
            errs = [float(np.linalg.norm(res.iris_px[e] - pup[e])) for e in pup]
            h, v = [], []
            for e, (a, b) in CORNERS.items():
                ca, cb = res.landmarks_px[a], res.landmarks_px[b]
                axis = cb - ca
                wdt = float(np.linalg.norm(axis))
                u = axis / wdt
                down = np.array([-u[1], u[0]])
                rel = res.iris_px[e] - 0.5 * (ca + cb)
                h.append(float(rel @ u) / wdt)
                v.append(-float(rel @ down) / wdt)
            row.update(detected=True, yaw_est=res.yaw_deg, iris_err_px=float(np.mean(errs)),
                       iris_err_iod=float(np.mean(errs)) / iod, h=float(np.mean(h)), v=float(np.mean(v)))
        rows.append(row)
    return rows


def sweep(sc, probe: FaceProbe, n: int, rig, seeds: list[int], *, depth_gain: float | None = None) -> list[dict]:
    """The stimulus rendered on face_centre for every seed, probed."""
    rows: list[dict] = []
    for seed in seeds:
        w = TwinWorld(sc, rig=rig, seed=seed, sensor_ids=["face_centre"], with_ids=False, depth_gain=depth_gain)
        try:
            rows += run(w, probe, n, rig)
        finally:
            w.close()
    return rows


def per_yaw(rows: list[dict], y: int) -> tuple[float, float]:
    """(detection rate, median head-yaw error) of the rows within 7.5 deg of yaw ``y``."""
    g = [r for r in rows if abs(r["yaw"] - y) < 7.5]
    det = [r for r in g if r["detected"]]
    return (len(det) / max(len(g), 1),
            float(np.median([abs(r["yaw_est"] - r["yaw"]) for r in det])) if det else float("nan"))


def gain_corr(x: np.ndarray, y: np.ndarray) -> tuple[float, float]:
    if len(x) < 3 or np.std(x) == 0 or np.std(y) == 0:
        return float("nan"), float("nan")
    return float(np.polyfit(x, y, 1)[0]), float(np.corrcoef(x, y)[0, 1])


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="seeds 0-1 (< 60 s)")
    ap.add_argument("--scenario", default="yaw_sweep", help="room and objects come from this scenario")
    ap.add_argument("--rig", default=None)
    ap.add_argument("--seed", type=int, default=None, help="one seed (default 0-4; --quick 0-1)")
    ap.add_argument("--identity", default=HELD_OUT_IDENTITY, help="the held-out face, reported beside the tuning one")
    ap.add_argument("--reliefs", default=",".join(f"{g:g}" for g in RELIEFS), help="depth reliefs (not with --quick)")
    a = ap.parse_args()
    rig = load_rig(a.rig) if a.rig else default_rig()
    seeds = [a.seed] if a.seed is not None else ([0, 1] if a.quick else [0, 1, 2, 3, 4])
    sc, n = stimulus(load_scenario(a.scenario, rig=rig), YAWS, GAZES)
    reliefs = [] if a.quick else [float(g) for g in a.reliefs.split(",") if float(g) != DEPTH_GAIN]
    with FaceProbe() as probe:
        rows = sweep(sc, probe, n, rig, seeds)
        held = sweep(replace(sc, identity=a.identity), probe, n, rig, seeds)
        relief_rows = {g: sweep(sc, probe, n, rig, seeds, depth_gain=g) for g in reliefs}
        bsc, bn = stimulus(sc, (30, 45), ((0, 0), (-7, 0), (7, 0)))
        bw = TwinWorld(bsc, rig=rig, seed=seeds[0], sensor_ids=["face_centre"], with_ids=False, depth_gain=0.0)
        try:
            base = run(bw, probe, bn, rig)
        finally:
            bw.close()
    out: dict[str, float] = {}
    print(f"scenario {sc.name}, seeds {seeds}, {len(rows)} renders of face_centre")
    print(" yaw  detect  crop_detect  yaw_err_deg  iris_err_px  iris_err_iod")
    for y in YAWS:
        g = [r for r in rows if abs(r["yaw"] - y) < 7.5]
        det = [r for r in g if r["detected"]]
        rate, yerr = per_yaw(rows, y)
        ierr = float(np.median([r["iris_err_px"] for r in det])) if det else float("nan")
        iiod = float(np.median([r["iris_err_iod"] for r in det])) if det else float("nan")
        crop = sum(r["detected_crop"] for r in g) / max(len(g), 1)
        print(f"{y:4d}  {rate:6.1%}  {crop:11.1%}  {yerr:11.2f}  {ierr:11.2f}  {iiod:12.3f}  (n={len(g)})")
        out[f"rate{y}"], out[f"yerr{y}"], out[f"ierr{y}"] = rate, yerr, ierr
    front = [r for r in rows if r["detected"] and abs(r["yaw"]) < 22.5]
    hz = [r for r in front if abs(r["gaze_pitch"] - np.median([q["gaze_pitch"] for q in front])) < 3]
    vt = [r for r in front if abs(r["gaze_yaw"] - np.median([q["gaze_yaw"] for q in front])) < 3]
    hg, hc = gain_corr(np.array([r["gaze_yaw"] for r in hz]), np.array([r["h"] for r in hz]))
    vg, vc = gain_corr(np.array([r["gaze_pitch"] for r in vt]), np.array([r["v"] for r in vt]))
    print(f"iris response (yaw <= 15): horizontal gain {hg:.4f} eye widths/deg, corr {hc:.3f} (n={len(hz)}); "
          f"vertical gain {vg:.4f}, corr {vc:.3f} (n={len(vt)})")
    for y in (30, 45):
        g = [r for r in base if abs(r["yaw"] - y) < 7.5]
        det = [r for r in g if r["detected"]]
        rate = len(det) / max(len(g), 1)
        yerr = float(np.median([abs(r["yaw_est"] - r["yaw"]) for r in det])) if det else float("nan")
        print(f"baseline flat photo card, yaw {y}: detect {rate:.1%}, yaw error {yerr:.2f} deg; "
              f"3D head / card detection ratio {out[f'rate{y}'] / max(rate, 1e-9):.2f}, "
              f"yaw error ratio {out[f'yerr{y}'] / yerr if det else float('nan'):.2f}")
    hr, he = per_yaw(held, 45), per_yaw(held, 30)
    print(f"held-out face {a.identity}: detection at yaw 45 {hr[0]:.1%} (tuning {out['rate45']:.1%}), head yaw error "
          f"at 30 {he[1]:.2f} deg (tuning {out['yerr30']:.2f})")
    errs = {DEPTH_GAIN: out["yerr30"], **{g: per_yaw(r, 30)[1] for g, r in relief_rows.items()}}
    spread = max(errs.values()) - min(errs.values()) if len(errs) > 1 else float("nan")
    print("head relief: yaw-30 head yaw error " + ", ".join(f"{g:g}: {e:.2f} deg" for g, e in sorted(errs.items()))
          + (f"; spread {spread:.2f} deg" if errs and len(errs) > 1 else " (reliefs not run with --quick)"))
    r = lambda x: None if not np.isfinite(x) else round(float(x), 3)  # noqa: E731
    print(json.dumps({"detect_rate_yaw30": round(out["rate30"], 4), "detect_rate_yaw45": round(out["rate45"], 4),
                      "head_yaw_err_deg_yaw30": round(out["yerr30"], 3), "iris_err_px_yaw0": round(out["ierr0"], 3),
                      "horizontal_gaze_corr": round(hc, 4), "vertical_gaze_corr": round(vc, 4),
                      "detect_rate_yaw45_heldout": r(hr[0]), "head_yaw_err_deg_yaw30_heldout": r(he[1]),
                      "head_yaw_err_relief_spread_deg": r(spread)}))


if __name__ == "__main__":
    main()
