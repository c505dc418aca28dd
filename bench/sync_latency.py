"""Sensor latencies measured with the event box's flash on the twin, and what applying them does.

Per seed, the twin of ``--scenario`` (``led_sync``: LED only on command, per-seed latencies,
webcams 20-120 ms, depth units 30-80 ms) runs live, every instant rendered in order, with the
emulated event box on a socat pty pair (its clock seconds off the host's and drifting, 1-3 ms
per reply) that lights the twin's LED on ``$FLASH``. ``gazetable calibrate sync``'s own code
(``calibration/sync.py`` over the service's drivers, wired as the CLI wires it) measures every
sensor; the error is against the latency the twin applied. Baseline, in the same process: the
status quo before this measurement, every sensor's latency taken as equal (error: each one's
distance from their mean).

Then the twin renders ``--skew-frames`` more instants as fast as it can, and their frames, in
stamp order (as they reach a host), go into two synchronizers of the daemon's policy (decide on
the reference face camera's frame; the frames' own stamps, not the host clock, set the
deadlines, as the frames come slower than real time): one without offsets (baseline), one with
the measured ones. The skew against truth is, per FrameSet, each sensor's scene time minus the reference
frame's scene time.

Goals (issue 22): ``latency_err_p95_ms`` <= 4 ms at 30 fps; ``skew_truth_p95_ms_after`` <=
``skew_truth_p95_ms_before`` / 3. Last line: JSON with those keys.
"""

from __future__ import annotations

import os

os.environ["DEPTHAI_PROTOCOL"] = "usb"
os.environ["DEPTHAI_TELEMETRY"] = "0"

import argparse  # noqa: E402
import contextlib  # noqa: E402
import dataclasses  # noqa: E402
import json  # noqa: E402
import logging  # noqa: E402
import tempfile  # noqa: E402
import time  # noqa: E402
from pathlib import Path  # noqa: E402

import numpy as np  # noqa: E402

from gazetable.calibration.sync import SyncPlan, measure_sync  # noqa: E402
from gazetable.calibration.sync_box import BoxLink  # noqa: E402
from gazetable.cli.compose import build_devices, eventbox_url, sensor_ids_for  # noqa: E402
from gazetable.core.rig import Rig, default_rig, load_rig, save_rig  # noqa: E402
from gazetable.core.types import Frame  # noqa: E402
from gazetable.drivers.twin.device import TwinDevice  # noqa: E402
from gazetable.drivers.twin.scenario import load_scenario  # noqa: E402
from gazetable.drivers.twin.world import sensor_latencies_ns  # noqa: E402
from gazetable.service.config import Config, DeviceConfig, EventBoxConfig  # noqa: E402
from gazetable.service.synchronizer import Synchronizer  # noqa: E402


def scaled_rig(scale: float) -> Rig:
    """The default rig with every camera at ``scale`` x its size (same views)."""
    rig = default_rig()
    sensors = {k: dataclasses.replace(v, camera=v.camera.scaled(int(v.camera.width * scale),
                                                                int(v.camera.height * scale)))
               for k, v in rig.sensors.items()}
    return dataclasses.replace(rig, sensors=sensors)


def measure(rig_path: Path, *, scenario: str, seed: int, flashes: int) -> tuple[dict[str, int], dict[str, int]]:
    """(measured, true) latency per sensor (ns) of one seed, through calibrate sync's code."""
    rig = load_rig(rig_path)
    cfg = Config(rig=rig_path, devices=[DeviceConfig(kind="twin", name="twin", scenario=scenario, seed=seed)],
                 eventbox=EventBoxConfig(url="twin"))
    sc = load_scenario(scenario, rig=rig)
    devices = build_devices(cfg, rig=rig, twin_skip_late=False)
    ids = sensor_ids_for(cfg, devices, rig)
    with contextlib.ExitStack() as stack:
        with BoxLink(eventbox_url(cfg, devices, stack)) as box:
            result = measure_sync(devices, box, sensor_ids=ids, plan=SyncPlan(fps=sc.fps, flashes=flashes, seed=seed))
    for sid, s in result.sensors.items():
        if s.problem:
            raise SystemExit(f"seed {seed}: {sid}: {s.problem}")
    measured = {sid: s.latency.offset_ns for sid, s in result.sensors.items() if s.latency is not None}
    return measured, sensor_latencies_ns(sc, rig, ids, seed=seed)


def skews(rig: Rig, *, scenario: str, seed: int, frames: int, offsets: dict[str, int]) -> dict[str, list[float]]:
    """Skew against truth (ms) of FrameSets without and with ``offsets``, on the same frames."""
    twin = TwinDevice(scenario, rig=rig, seed=seed, realtime=False, loop=True, with_ids=False)
    ref = rig.by_role("face_cam")[0].sensor_id
    ids = list(rig.sensors)
    period = int(1e9 / twin.fps)
    # the frames come slower than real time: only their own stamps decide (no host-clock deadline)
    opts = {"period_ns": period, "wait_for": "reference", "reference_sensor": ref, "host_slack_ns": 10**15}
    syncs = {"before": Synchronizer(ids, **opts), "after": Synchronizer(ids, offsets_ns=offsets, **opts)}
    out: dict[str, list[float]] = {"before": [], "after": [], "missing_before": [], "missing_after": []}
    pending: list[Frame] = []
    with twin:
        for _ in range(frames):
            pending += twin.read()
            pending.sort(key=lambda f: f.t_ns)
            horizon = pending[-1].t_ns - max(offsets.values(), default=0) - 2 * period
            while pending and pending[0].t_ns < horizon:  # what has reached the host by now, in order
                f = pending.pop(0)
                for name, sync in syncs.items():
                    sync.push(f)
                    while (fs := sync.next(0.0)) is not None:
                        r = fs.frames.get(ref)
                        if r is not None:
                            out[name] += [abs(x.device_t_ns - r.device_t_ns) / 1e6 for k, x in fs.frames.items()
                                          if k != ref]
                            out[f"missing_{name}"].append(len(fs.missing) / (len(ids) - 1))
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="one seed, 6 flashes, half-size cameras (< 60 s)")
    ap.add_argument("--seed", type=int, default=0, help="first seed")
    ap.add_argument("--seeds", type=int, default=None, help="seeds measured (default 4, --quick 1)")
    ap.add_argument("--scenario", default="led_sync")
    ap.add_argument("--rig", type=Path, default=None, help="rig file (default: the embedded rig at --scale)")
    ap.add_argument("--scale", type=float, default=None, help="camera size factor of the default rig (default 1, --quick 0.5)")
    ap.add_argument("--flashes", type=int, default=None, help="measured flashes per seed (default 20, --quick 6)")
    ap.add_argument("--skew-frames", type=int, default=None, help="instants of the skew pass (default 300, --quick 45)")
    args = ap.parse_args()
    logging.basicConfig(level=logging.WARNING, format="%(levelname)s %(name)s: %(message)s")
    seeds = range(args.seed, args.seed + (args.seeds or (1 if args.quick else 4)))
    flashes = args.flashes or (6 if args.quick else 20)
    skew_frames = args.skew_frames or (45 if args.quick else 300)
    cpu0, wall0 = time.process_time(), time.perf_counter()
    with tempfile.TemporaryDirectory() as tmp:
        rig_path = args.rig or Path(tmp) / "rig.toml"
        if args.rig is None:
            save_rig(scaled_rig(args.scale or (0.5 if args.quick else 1.0)), rig_path)
        rig = load_rig(rig_path)
        fps = load_scenario(args.scenario, rig=rig).fps
        errs, base_errs = [], []
        skew: dict[str, list[float]] = {"before": [], "after": [], "missing_before": [], "missing_after": []}
        for seed in seeds:
            measured, truth = measure(rig_path, scenario=args.scenario, seed=seed, flashes=flashes)
            mean = float(np.mean(list(truth.values())))
            for sid in sorted(truth):
                err = (measured[sid] - truth[sid]) / 1e6
                errs.append(abs(err))
                base_errs.append(abs(truth[sid] - mean) / 1e6)
                print(f"seed {seed} {sid}: measured {measured[sid] / 1e6:6.2f} ms, true {truth[sid] / 1e6:6.2f} ms, "
                      f"error {err:+.2f} ms")
            for k, v in skews(rig, scenario=args.scenario, seed=seed, frames=skew_frames, offsets=measured).items():
                skew[k] += v
    cpu, wall = time.process_time() - cpu0, time.perf_counter() - wall0
    p95 = float(np.percentile(errs, 95))
    base_p95 = float(np.percentile(base_errs, 95))
    before, after = (float(np.percentile(skew[k], 95)) for k in ("before", "after"))
    load = os.getloadavg()
    print(f"latency error p95 {p95:.2f} ms over {len(errs)} sensor measurements ({len(seeds)} seeds x "
          f"{flashes} flashes at {fps:.0f} fps; goal <= 4 ms); assumed-equal baseline {base_p95:.2f} ms "
          f"(ratio {p95 / base_p95:.3f})")
    print(f"FrameSet skew against truth p95: {before:.1f} ms without offsets, {after:.1f} ms with "
          f"(ratio {after / before if before else float('nan'):.3f}; goal <= 1/3); missing share "
          f"{np.mean(skew['missing_before']):.3f} -> {np.mean(skew['missing_after']):.3f}")
    print(f"{cpu:.1f} CPU s, {wall:.1f} s wall, load average {load[0]:.2f} {load[1]:.2f} {load[2]:.2f}")
    print(json.dumps({"latency_err_p95_ms": round(p95, 3), "latency_err_p95_ms_assumed_equal": round(base_p95, 3),
                      "skew_truth_p95_ms_before": round(before, 3), "skew_truth_p95_ms_after": round(after, 3),
                      "seeds": len(seeds), "flashes": flashes, "fps": fps, "cpu_s": round(cpu, 1),
                      "wall_s": round(wall, 1), "load_1min": round(load[0], 2)}))


if __name__ == "__main__":
    main()
