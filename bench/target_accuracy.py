"""What the child looks at, scored end to end: the published target against the twin's truth.

    python bench/target_accuracy.py [--quick] [--scenario session_mix,eye_contact,joint_attention]
                                    [--rig FILE] [--seed 0,1,2,3,4] [--identity grace_hopper]

Each rendered scenario (30 fps, five sensors, exact truth per frame) is replayed through the
daemon as ``gazetable replay`` wires it (bench/target_run.py), on the rig the calibration wizard
recovered from the twin's board views (``calibrate run --twin``), with the child's gaze model
from the wizard's offline fit on the same child's nine-target recording (bench/target_prep.py;
the live calibration does not exist yet), and without it (the uncalibrated baseline, same
process). A scripted robot publishes the cues and its head pose on the bus; the published
``attention`` / ``episodes`` (from another process) and the store's rows are scored
(bench/target_score.py): per-frame accuracy, balanced accuracy and the confusion matrix, eye
contact as episodes, joint attention per cue. Beside them: the held-out face (``--identity``),
the three head reliefs, camera-relative yaw bins, and a real-time pass of session_mix (its
frame rate and dropped share, on the first seed's whole session_mix). The variants run the first
``VARIANT_S`` of session_mix. Default: seeds 0-4 (renders ~2.5 CPU-hours once, then ~60-90 min a run on two
loaded cores); ``--quick``: seed 0, the first 5 s of session_mix, calibrated and uncalibrated.
Last line: JSON (the issue's keys).
"""

from __future__ import annotations

import os

os.environ["DEPTHAI_PROTOCOL"] = "usb"
os.environ["DEPTHAI_TELEMETRY"] = "0"
os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")  # as the service's entry point

import argparse  # noqa: E402
import json  # noqa: E402
import logging  # noqa: E402
import sys  # noqa: E402
import time  # noqa: E402
from pathlib import Path  # noqa: E402
from typing import Any  # noqa: E402

import numpy as np  # noqa: E402

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))
from bench import target_prep as prep  # noqa: E402
from bench.target_run import CHILD, PassResult, run_pass  # noqa: E402
from bench.target_score import (CHANGE_FRAMES, EyeContactScore, FrameScore, JointAttentionScore, frame_index,  # noqa: E402
                                gaze_errors, score_eye_contact, score_frames, score_joint_attention, track_names)
from bench.target_truth import FACES, Interval, load_truth  # noqa: E402
from gazetable.core.rig import default_rig, load_rig  # noqa: E402
from gazetable.drivers.twin.head import DEPTH_GAIN, HELD_OUT_IDENTITY, TUNING_IDENTITY  # noqa: E402
from gazetable.drivers.twin.scenario import load_scenario  # noqa: E402

logger = logging.getLogger("bench.target_accuracy")
SCENARIOS = ("session_mix", "eye_contact", "joint_attention")
RELIEFS = (1.0, DEPTH_GAIN, 1.6)
VARIANT_S = 24.0  # session_mix's first lap of its script: every class of it
QUICK_S = 5.0
SANTOS_2024 = 0.795  # mean accuracy therapist / robot / other, 12 autistic children (IEEE TNSRE 32:2220)
CHONG_2020 = (0.936, 0.943)  # eye-contact precision / recall (Nature Communications 11:6386)
GOALS = {"frame_accuracy": 0.92, "balanced_accuracy": 0.85, "eye_contact_precision": 0.95,
         "eye_contact_recall": 0.95, "ja_latency_err_p95_ms": 100.0}


class Scores:
    """Frame, eye-contact and joint-attention scores pooled over passes."""

    def __init__(self) -> None:
        self.frames, self.ec, self.ja = FrameScore(), EyeContactScore(), JointAttentionScore()
        self.passes: list[str] = []
        self.gaze_err: dict[str, list[tuple[float, float]]] = {}  # camera-relative yaw bin -> (|h|, |v|) deg


def published_bouts(res: PassResult, index: dict[int, int], truth: Any) -> list[Interval]:
    """The published eye-contact episodes (from Zenoh) in scene time."""
    ks = np.array(sorted(index))
    out = []
    for e in res.bus_episodes:
        if e.get("kind") != "eye_contact" or e.get("target") not in FACES:
            continue
        a, b = (index.get(int(e[k])) for k in ("start_ns", "end_ns"))
        if a is None or b is None:  # an episode's ends are FrameSet times; else the nearest frame
            a, b = (index[int(ks[min(np.searchsorted(ks, int(e[k])), len(ks) - 1)])] for k in ("start_ns", "end_ns"))
        out.append(Interval(e["target"], float(truth.t_s[a]), float(truth.t_s[b])))
    return out


def score_pass(res: PassResult, truth: Any, *, camera_poses: dict[str, Any], until_s: float | None = None
               ) -> tuple[FrameScore, EyeContactScore, JointAttentionScore, dict[str, Any]]:
    index = frame_index(truth, res.start_ns)
    names = track_names(truth, res.bus_objects, index)
    fr = score_frames(truth, res.attention, index, names, camera_poses=camera_poses, until_s=until_s)
    end = float(truth.t_s[-1]) if until_s is None else until_s
    ec = score_eye_contact(truth, published_bouts(res, index, truth), end_s=end)
    ja = score_joint_attention(truth.cues, res.bus_episodes)
    stored = {int(a.t_ns): a.map_target for a in res.attention}
    agree = [stored.get(t) == m for t, m in res.bus_attention.items()]
    bus = {"bus_coverage": len(res.bus_attention) / max(len(stored), 1), "bus_agreement": float(np.mean(agree)) if agree else 0.0,
           "store_episodes": len(res.episodes), "bus_episodes": len(res.bus_episodes)}
    bus["gaze_err"] = gaze_errors(truth, res.gaze, index, camera_poses=camera_poses)
    return fr, ec, ja, bus


def one(label: str, session: Path, *, scenario: str, rig_path: Path | None, true_rig: Any, params: Any, realtime: bool,
        into: list[Scores], log: list[str], first_s: tuple[float, list[Scores]] | None = None,
        oracle: frozenset[str] = frozenset(), before_fixes: bool = False) -> tuple[PassResult, FrameScore]:
    """One pass, scored into ``into`` (and its first ``first_s[0]`` seconds into ``first_s[1]``)."""
    events = list(load_scenario(scenario, rig=true_rig).events)
    truth = load_truth(session, scenario_events=events)
    rest = np.asarray(true_rig.targets["robot"].position_mm, dtype=np.float64) if "robot" in true_rig.targets else None
    res = run_pass(session, truth, rig_path=rig_path, params=params, realtime=realtime, events=events,
                   true_rest_mm=rest, oracle=oracle, before_fixes=before_fixes)
    poses = {sid: s.T_table_sensor for sid, s in true_rig.sensors.items()}
    fr, ec, ja, bus = score_pass(res, truth, camera_poses=poses)
    for sc in into:
        sc.frames.add(fr)
        sc.ec.add(ec)
        sc.ja.add(ja)
        sc.passes.append(label)
        for b, v in bus["gaze_err"].items():
            sc.gaze_err.setdefault(b, []).extend(v)
    if first_s is not None:
        part = score_pass(res, truth, camera_poses=poses, until_s=first_s[0])[0]
        for sc in first_s[1]:
            sc.frames.add(part)
    line = (f"{label}: {fr.n} frames, accuracy {fr.accuracy:.3f}, balanced {fr.balanced:.3f}, "
            f"no output {fr.no_output}, no face {fr.no_gaze}; eye contact {ec.matched_published}/{ec.published} "
            f"published matched, {ec.matched_true}/{ec.true_bouts} true found; JA {ja.agree}/{ja.cues} agree; "
            f"{res.framesets} FrameSets in {res.wall_s:.1f} s ({res.framesets / max(res.wall_s, 1e-9):.1f}/s, "
            f"CPU {res.cpu_s:.0f} s), superseded {res.sync.get('superseded', 0)}, replaced {res.handoff_replaced}, "
            f"skipped {res.skipped_frames}; bus {bus['bus_coverage']:.3f} of stored attention, agreement "
            f"{bus['bus_agreement']:.3f}; robot poses {res.published_poses} sent {res.robot_pose}, cues {res.published_cues}")
    print(line, flush=True)
    log.append(line)
    return res, fr


def print_confusion(fr: FrameScore, title: str) -> None:
    truths = sorted({t for t, _ in fr.confusion})
    preds = sorted({p for _, p in fr.confusion} | set(truths))
    w = max(8, *(len(p) for p in preds))
    print(f"\n{title}: confusion (rows truth, columns published; frames)")
    print(" " * (w + 1) + " ".join(f"{p[:w]:>{w}}" for p in preds) + f" {'recall':>7}")
    rec = fr.recalls()
    for t in truths:
        print(f"{t[:w]:>{w}} " + " ".join(f"{fr.confusion.get((t, p), 0):>{w}}" for p in preds) + f" {rec.get(t, 0):7.3f}")
    errs = sorted(((c, t, p) for (t, p), c in fr.confusion.items() if t != p), reverse=True)[:6]
    print("largest error sources: " + "; ".join(f"{t} -> {p}: {c} frames ({c / max(fr.n, 1):.1%})" for c, t, p in errs))
    wrong = fr.n - fr.correct
    print(f"{wrong} wrong frames ({wrong / max(fr.n, 1):.1%}), {fr.errors_near_change} of them within "
          f"{CHANGE_FRAMES} frames of a change of the true target ({fr.errors_in_saccade} inside saccades); "
          f"no output {fr.no_output}, no face {fr.no_gaze}")


def r3(x: float) -> float | None:
    return None if x is None or not np.isfinite(x) else round(float(x), 4)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--quick", action="store_true", help=f"seed 0, the first {QUICK_S:g} s of session_mix")
    ap.add_argument("--scenario", default=",".join(SCENARIOS), help="comma-separated scenarios")
    ap.add_argument("--rig", type=Path, default=None, help="the twin's (true) rig; the daemon gets the wizard's")
    ap.add_argument("--seed", default=None, help="comma-separated seeds (default 0-4; --quick 0)")
    ap.add_argument("--identity", default=HELD_OUT_IDENTITY, help="the held-out face, reported beside the tuning one")
    ap.add_argument("--no-realtime", action="store_true", help="skip the real-time pass")
    ap.add_argument("--no-variants", action="store_true", help="skip the held-out face and the reliefs")
    ap.add_argument("--variant-seconds", type=float, default=VARIANT_S,
                    help="the first seconds of session_mix the variants (and their tuning-face baseline) cover")
    ap.add_argument("--reliefs", default=",".join(f"{g:g}" for g in RELIEFS),
                    help="head reliefs (DEPTH_GAIN) of the relief variants; the spread needs all three")
    ap.add_argument("--variant-seeds", default="0,1,2", help="seeds of the held-out face, the reliefs and the "
                                                             "before-the-fixes baseline")
    ap.add_argument("--no-before", action="store_true", help="skip the pass with the stages before the two fixes")
    ap.add_argument("--oracle", default="", help="also a pass with exact inputs: comma-separated gaze (the true gaze "
                                                 "ray into attention), pose (the true robot pose), rig (the twin's rig)")
    args = ap.parse_args(argv)
    logging.basicConfig(level=logging.WARNING, format="%(levelname)s %(name)s: %(message)s")
    true_rig = load_rig(args.rig) if args.rig else default_rig()
    seeds = [int(s) for s in args.seed.split(",")] if args.seed else ([0] if args.quick else [0, 1, 2, 3, 4])
    scenarios = ["session_mix"] if args.quick else [s.strip() for s in args.scenario.split(",") if s.strip()]
    t_start, c_start = time.monotonic(), time.process_time()
    rig_path = prep.wizard_rig(args.rig)
    print(f"rig: the wizard's {rig_path} (calibrate run --twin against {args.rig or 'the default rig'})")
    cal, unc, held, orc, before, after = Scores(), Scores(), Scores(), Scores(), Scores(), Scores()
    oracle = frozenset(o.strip() for o in args.oracle.split(",") if o.strip())
    if oracle - {"gaze", "pose", "rig"}:
        ap.error(f"--oracle: unknown {sorted(oracle - {'gaze', 'pose', 'rig'})}; choose from gaze, pose, rig")
    variant_seeds = {int(s) for s in args.variant_seeds.split(",") if s.strip()}
    per_scn: dict[str, Scores] = {s: Scores() for s in scenarios}
    relief: dict[float, Scores] = {g: Scores() for g in RELIEFS}
    try:
        reliefs = {float(g) for g in args.reliefs.split(",") if g.strip()}
    except ValueError:
        ap.error(f"--reliefs: not a comma-separated list of numbers: {args.reliefs!r}")
    if not 0 < args.variant_seconds <= 600:
        ap.error(f"--variant-seconds: expected 0 < s <= 600, got {args.variant_seconds:g}")
    if reliefs - set(RELIEFS):
        ap.error(f"--reliefs: {sorted(reliefs - set(RELIEFS))} not among {list(RELIEFS)}")
    log: list[str] = []
    realtime: dict[str, float] = {}
    paced_accuracy = float("nan")
    for seed in seeds:
        calib = prep.render(prep.CALIB_SCENARIO, rig_path=args.rig, seed=seed, identity=TUNING_IDENTITY,
                            depth_gain=DEPTH_GAIN, seconds=None)
        params, info = prep.child_fit(calib, rig_path, child=CHILD)
        print(f"seed {seed}: offline gaze fit (the wizard's calibrate_gaze on the gaze_calib recording) a0={params.a0:.3f} "
              f"a1={params.a1:.4f} b0={params.b0:.3f} b1={params.b1:.4f}, residual {info['residual_deg']:.2f} deg, "
              f"fixated {len(info['fixated'])}/9", flush=True)
        for scn in scenarios:
            sess = prep.render(scn, rig_path=args.rig, seed=seed, identity=TUNING_IDENTITY, depth_gain=DEPTH_GAIN,
                               seconds=QUICK_S if args.quick else None)
            # session_mix's first lap: the tuning face beside the held-out face and the reliefs
            first = (args.variant_seconds, [relief[DEPTH_GAIN]]) if scn == "session_mix" and not args.quick else None
            _, fr = one(f"seed {seed} {scn} calibrated", sess, scenario=scn, rig_path=rig_path, true_rig=true_rig,
                        params=params, realtime=False, into=[cal, per_scn[scn]] + ([after] if seed in variant_seeds else []),
                        log=log, first_s=first)
            if scn == "session_mix" and seed == seeds[0]:
                paced_accuracy = fr.accuracy  # the real-time pass replays this session
            one(f"seed {seed} {scn} uncalibrated", sess, scenario=scn, rig_path=rig_path, true_rig=true_rig,
                params=None, realtime=False, into=[unc], log=log)
            if not args.quick and not args.no_before and seed in variant_seeds:
                one(f"seed {seed} {scn} calibrated, before the fixes", sess, scenario=scn, rig_path=rig_path,
                    true_rig=true_rig, params=params, realtime=False, into=[before], log=log, before_fixes=True)
            if oracle:
                one(f"seed {seed} {scn} oracle {'+'.join(sorted(oracle))}", sess, scenario=scn,
                    rig_path=None if "rig" in oracle else rig_path, true_rig=true_rig, params=params,
                    realtime=False, into=[orc], log=log, oracle=oracle)
        if args.quick or args.no_variants or seed not in variant_seeds:
            continue
        variants = [(args.identity, DEPTH_GAIN, [held])] + [(TUNING_IDENTITY, g, [relief[g]]) for g in RELIEFS
                                                             if g != DEPTH_GAIN and g in reliefs]
        for ident, gain, into in variants:
            c = prep.render(prep.CALIB_SCENARIO, rig_path=args.rig, seed=seed, identity=ident, depth_gain=gain,
                            seconds=None)
            p, inf = prep.child_fit(c, rig_path, child=CHILD)
            sess = prep.render("session_mix", rig_path=args.rig, seed=seed, identity=ident, depth_gain=gain,
                               seconds=args.variant_seconds)
            one(f"seed {seed} session_mix {ident} relief {gain:g} calibrated (fit residual {inf['residual_deg']:.2f} deg)",
                sess, scenario="session_mix", rig_path=rig_path, true_rig=true_rig, params=p, realtime=False,
                into=into, log=log)
    if not args.quick and not args.no_realtime and "session_mix" in scenarios:
        seed = seeds[0]
        calib = prep.render(prep.CALIB_SCENARIO, rig_path=args.rig, seed=seed, identity=TUNING_IDENTITY,
                            depth_gain=DEPTH_GAIN, seconds=None)
        params, _ = prep.child_fit(calib, rig_path, child=CHILD)
        sess = prep.render("session_mix", rig_path=args.rig, seed=seed, identity=TUNING_IDENTITY, depth_gain=DEPTH_GAIN,
                           seconds=None)
        res, fr = one(f"seed {seed} session_mix real-time (30 fps replay) calibrated", sess, scenario="session_mix",
                      rig_path=rig_path, true_rig=true_rig, params=params, realtime=True, into=[Scores()], log=log)
        realtime = {"fps": res.framesets / max(res.wall_s, 1e-9), "dropped": 1.0 - res.framesets / max(fr.n, 1),
                    "accuracy": fr.accuracy, "paced_accuracy": paced_accuracy}
    if before.frames.n:
        print_confusion(before.frames, "before the fixes, all scenarios, calibrated")
        for name, sc in (("before the fixes", before), ("after", after)):
            print(f"{name} (seeds {sorted(variant_seeds & set(seeds))}, same run): frame accuracy {sc.frames.accuracy:.3f}, "
                  f"balanced {sc.frames.balanced:.3f}, eye contact precision {sc.ec.precision:.3f} recall "
                  f"{sc.ec.recall:.3f}, JA agreement {sc.ja.agreement:.3f}, latency error p95 {sc.ja.p95_ms:.0f} ms")
    if orc.frames.n:
        print_confusion(orc.frames, f"oracle {'+'.join(sorted(oracle))}, all scenarios")
        print(f"oracle {'+'.join(sorted(oracle))}: frame accuracy {orc.frames.accuracy:.3f}, balanced "
              f"{orc.frames.balanced:.3f}, eye contact precision {orc.ec.precision:.3f} recall {orc.ec.recall:.3f}, "
              f"JA agreement {orc.ja.agreement:.3f}, latency error p95 {orc.ja.p95_ms:.0f} ms")
    return report(args, seeds, scenarios, cal, unc, held, relief, per_scn, realtime, t_start, c_start)


def report(args: Any, seeds: list[int], scenarios: list[str], cal: Scores, unc: Scores, held: Scores,
           relief: dict[float, Scores], per_scn: dict[str, Scores], realtime: dict[str, float], t_start: float,
           c_start: float) -> int:
    for scn, sc in per_scn.items():
        print_confusion(sc.frames, f"{scn}, calibrated, seeds {seeds}")
    print_confusion(cal.frames, f"all scenarios, calibrated, seeds {seeds}")
    fa, ba = cal.frames.accuracy, cal.frames.balanced
    ua = unc.frames.accuracy if unc.frames.n else float("nan")
    print(f"\nframe accuracy {fa:.3f} (goal >= 0.92; uncalibrated {ua:.3f}, ratio {fa / ua if ua else float('nan'):.2f}; "
          f"Santos et al. 2024: {SANTOS_2024:.3f}, ratio {fa / SANTOS_2024:.2f}); balanced accuracy {ba:.3f} (goal >= 0.85; "
          f"classes absent from a scenario are left out of its mean)")
    print("camera-relative yaw (head forward vs the selected camera's axis): " + ", ".join(
        f"{b} deg {c / n:.3f} (n={n})" for b, (n, c) in sorted(cal.frames.by_yaw.items(), key=lambda x: int(x[0].split('-')[0].rstrip('+')))))
    print("published gaze vs truth on fixations, mean |yaw| / |pitch| error by camera-relative yaw: " + ", ".join(
        f"{b} deg {np.mean([h for h, _ in v]):.2f} / {np.mean([p for _, p in v]):.2f} (n={len(v)})"
        for b, v in sorted(cal.gaze_err.items(), key=lambda x: int(x[0].split('-')[0].rstrip('+')))))
    ec = cal.ec
    print(f"eye contact: precision {ec.precision:.3f}, recall {ec.recall:.3f} (goals >= 0.95; Chong et al. 2020 "
          f"{CHONG_2020[0]:.3f} / {CHONG_2020[1]:.3f}); {ec.published} published bouts, {ec.true_bouts} true, "
          f"{ec.set_aside_5deg} on 5-deg near-misses set aside; near-misses that drew a bout: "
          + ", ".join(f"{b} deg {ec.near_miss_hits[b]}/{ec.near_misses[b]}" for b in sorted(ec.near_misses))
          + (f"; uncalibrated precision {unc.ec.precision:.3f}, recall {unc.ec.recall:.3f}" if unc.frames.n else ""))
    ja = cal.ja
    print(f"joint attention: {ja.agree}/{ja.cues} cues agree ({ja.agreement:.3f}), {ja.missing} without an episode; "
          f"latency error p95 {ja.p95_ms:.0f} ms (goal <= 100), mean {np.mean(ja.latency_err_ms) if ja.latency_err_ms else float('nan'):.0f} ms")
    for cue_id, t_ok, got, t_lat, lat in ja.rows:
        print(f"  cue {cue_id}: truth {'follows' if t_ok else 'no'}{f' after {t_lat:.2f} s' if t_lat is not None else ''}, "
              f"published {got}{f' after {lat:.2f} s' if lat is not None else ''}")
    hold = held.frames.accuracy if held.frames.n else float("nan")
    rel = {g: s.frames.accuracy for g, s in relief.items() if s.frames.n}
    spread = (max(rel.values()) - min(rel.values())) if len(rel) == len(RELIEFS) else float("nan")
    if held.frames.n:
        base = relief[DEPTH_GAIN].frames.accuracy
        print(f"held-out face {args.identity}: frame accuracy {hold:.3f} vs tuning face {base:.3f} on the same "
              f"{args.variant_seconds:g} s (gap {base - hold:+.3f}; > 0.05 is a finding for docs/BENCHMARKS.md)")
    if rel:
        print("head relief (DEPTH_GAIN): " + ", ".join(f"{g:g}: {a:.3f}" for g, a in sorted(rel.items()))
              + f"; spread {spread:.3f}")
    if realtime:
        print(f"real-time pass: {realtime['fps']:.1f} FrameSets/s, dropped share {realtime['dropped']:.3f}, "
              f"accuracy {realtime['accuracy']:.3f} (the non-paced pass of the same session: "
              f"{realtime['paced_accuracy']:.3f})")
    print(f"done in {time.monotonic() - t_start:.0f} s wall, {time.process_time() - c_start:.0f} s CPU of this process "
          f"(load {os.getloadavg()[0]:.1f})")
    out = {"frame_accuracy": r3(fa), "balanced_accuracy": r3(ba), "eye_contact_precision": r3(ec.precision),
           "eye_contact_recall": r3(ec.recall), "ja_latency_err_p95_ms": r3(ja.p95_ms),
           "frame_accuracy_uncalibrated": r3(ua), "frame_accuracy_heldout_identity": r3(hold),
           "frame_accuracy_relief_spread": r3(spread), "realtime_fps": r3(realtime.get("fps", float("nan"))),
           "realtime_dropped_share": r3(realtime.get("dropped", float("nan")))}
    print(json.dumps(out))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
