"""Twin render speed: one face camera at 1280x720, and a full five-sensor frameset.

Figures are per CPU-second with llvmpipe limited to one thread (LP_NUM_THREADS=1), i.e. renders
per second on one dedicated core, which the shared 2-core machine cannot give as wall time; wall
rates are printed too. Baseline (same process): the same scene drawn into a bare colour-only
framebuffer with no id/z targets, no distortion remap and no truth; the ratio says what the
multi-target pass, the lens remap and the truth cost. Goal: >= 30 face renders/s on one core.
Last line: JSON with keys face_renders_per_s, framesets_per_s.
"""

from __future__ import annotations

import os

os.environ["DEPTHAI_PROTOCOL"] = "usb"
os.environ["DEPTHAI_TELEMETRY"] = "0"
os.environ.setdefault("LP_NUM_THREADS", "1")  # llvmpipe on one core

import argparse  # noqa: E402
import json  # noqa: E402
import time  # noqa: E402

import numpy as np  # noqa: E402

from gazetable.core.rig import default_rig, load_rig  # noqa: E402
from gazetable.drivers.twin.world import TwinWorld  # noqa: E402


def _timed(fn, n: int) -> tuple[float, float]:
    """(per CPU-second, per wall-second) rates of ``n`` calls."""
    fn(0)
    c0, w0 = time.process_time(), time.perf_counter()
    for k in range(n):
        fn(k)
    return n / max(time.process_time() - c0, 1e-9), n / max(time.perf_counter() - w0, 1e-9)


def bare_rate(world: TwinWorld, sensor_id: str, n: int, t0: float) -> float:
    """Baseline: the same draw calls into a plain RGBA framebuffer, read back, nothing else."""
    r = world.renderer
    tgt = r.targets[sensor_id]
    ctx = r.gl.ctx
    fbo = ctx.framebuffer(color_attachments=[ctx.renderbuffer(tgt.size, 4)], depth_attachment=ctx.depth_renderbuffer(tgt.size))
    real_fbo = tgt.fbo
    tgt.fbo = fbo
    real_read = tgt.read
    tgt.read = lambda **_: (np.frombuffer(fbo.read(components=3, alignment=1), np.uint8), None, None)
    try:
        return _timed(lambda k: r.render(world.moment(t0 + k / 30.0).state, sensor_id), n)[0]
    finally:
        tgt.fbo, tgt.read = real_fbo, real_read
        fbo.release()


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="fewer frames and seeds (< 60 s)")
    ap.add_argument("--scenario", default="gaze_eval")
    ap.add_argument("--rig", default=None, help="rig file (default: built-in)")
    ap.add_argument("--seed", type=int, default=None, help="one seed (default: 0-4; --quick: 0-1)")
    a = ap.parse_args()
    rig = load_rig(a.rig) if a.rig else default_rig()
    seeds = [a.seed] if a.seed is not None else ([0, 1] if a.quick else [0, 1, 2, 3, 4])
    n_face, n_set = (20, 6) if a.quick else (90, 30)
    face_cpu, face_wall, set_cpu, set_wall, colour_cpu, base_cpu = [], [], [], [], [], []
    for seed in seeds:
        fw = TwinWorld(a.scenario, rig=rig, seed=seed, sensor_ids=["face_centre"])
        c, w = _timed(lambda k: fw.render(2.0 + k / 30.0), n_face)
        face_cpu.append(c)
        face_wall.append(w)
        r = fw.renderer
        colour_cpu.append(_timed(lambda k: r.render(fw.moment(2.0 + k / 30.0).state, "face_centre", with_ids=False,
                                                    with_z=False), n_face)[0])
        base_cpu.append(bare_rate(fw, "face_centre", n_face, 2.0))
        fw.close()
        sw = TwinWorld(a.scenario, rig=rig, seed=seed)
        c, w = _timed(lambda k: sw.render(2.0 + k / 30.0), n_set)
        set_cpu.append(c)
        set_wall.append(w)
        sw.close()
        print(f"seed {seed}: face {face_cpu[-1]:.1f}/CPU-s ({face_wall[-1]:.1f}/s wall), colour-only {colour_cpu[-1]:.1f}, "
              f"bare baseline {base_cpu[-1]:.1f}; frameset {set_cpu[-1]:.2f}/CPU-s ({set_wall[-1]:.2f}/s wall)")
    face, sets = float(np.median(face_cpu)), float(np.median(set_cpu))
    base = float(np.median(base_cpu))
    print(f"scenario {a.scenario}, seeds {seeds}, LP_NUM_THREADS={os.environ['LP_NUM_THREADS']}")
    print(f"face camera 1280x720 (colour + ids + z, distortion, truth): {face:.1f} renders per CPU-second "
          f"(goal >= 30), colour only {np.median(colour_cpu):.1f}")
    print(f"baseline bare colour pass: {base:.1f}/CPU-s; full / baseline ratio {face / base:.2f}")
    print(f"five-sensor frameset with truth and depth: {sets:.2f} per CPU-second")
    print(json.dumps({"face_renders_per_s": round(face, 2), "framesets_per_s": round(sets, 2)}))


if __name__ == "__main__":
    main()
