"""Capture threads + synchronizer on a replayed five-sensor session at 30 fps (issue 2 benchmark).

A synthetic session (3 colour 1280x720 MJPG, 2 colour 640x400 + 16-bit PNG depth, moving
textured content, +-2 ms stamp jitter as USB delivery has) is written with SessionWriter into a
temporary folder. Baseline, in this process: decoding every frame of the session alone
(VideoCapture.read + PNG imread), as CPU seconds per second of 30 fps content. Then five
ReplayDevices (one per sensor, a common start time, looping, at recorded timing) run through
five CaptureThreads into one Synchronizer, with a consumer pulling FrameSets, for 60 s
(``--quick``: 15 s). The process CPU over that run minus the decode baseline is the capture +
sync overhead by subtraction. That figure moves between runs (five decoding threads' GIL and
scheduling costs fall on either side), so a third run measures the overhead directly: the same
devices, threads and synchronizer with the MJPG frames handed on encoded (``ReplayDevice(encoded=
True)``, as the daemon runs them; nothing decodes colour), its CPU minus the depth PNG decoding
of the frames it delivered. Goal: 30 framesets/s, <= 0.1 % dropped, overhead < 10 % of one core.

Last line: JSON with framesets_per_s, dropped_share, skew_p95_ms, decode_share_of_core,
overhead_share_of_core.
"""

from __future__ import annotations

import os

os.environ["DEPTHAI_PROTOCOL"] = "usb"
os.environ["DEPTHAI_TELEMETRY"] = "0"

import argparse  # noqa: E402
import json  # noqa: E402
import logging  # noqa: E402
import tempfile  # noqa: E402
import threading  # noqa: E402
import time  # noqa: E402
from pathlib import Path  # noqa: E402
from typing import Any  # noqa: E402

import cv2  # noqa: E402

from gazetable.core.rig import default_rig, load_rig  # noqa: E402
from gazetable.core.types import Frame  # noqa: E402
from gazetable.drivers.base import StreamInfo  # noqa: E402
from gazetable.drivers.capture import CaptureThread  # noqa: E402
from gazetable.drivers.fault import write_synthetic_session  # noqa: E402
from gazetable.drivers.replay import ReplayDevice, open_video  # noqa: E402
from gazetable.drivers.session_format import read_manifest  # noqa: E402
from gazetable.service.synchronizer import Synchronizer  # noqa: E402

FPS = 30.0
STREAMS = [StreamInfo("face_right", "face_cam", 1280, 720, FPS), StreamInfo("face_centre", "face_cam", 1280, 720, FPS),
           StreamInfo("face_left", "face_cam", 1280, 720, FPS),
           StreamInfo("oak_child", "child_depth", 640, 400, FPS, has_depth=True),
           StreamInfo("oak_table", "table_depth", 640, 400, FPS, has_depth=True)]


def decode_only(path: Path) -> dict[str, tuple[float, int, float]]:
    """Per sensor: CPU seconds to decode every frame once (colour and depth), the frame count, and
    the depth PNGs' share of those seconds."""
    m = read_manifest(path)
    out = {}
    for s in m.streams:
        cpu0 = time.process_time()
        depth_s = 0.0
        cap = open_video(path / s.video, s.codec)  # the decoder replay uses
        k = 0
        while True:
            ok, _img = cap.read()
            if not ok:
                break
            if s.depth is not None:
                d0 = time.process_time()
                cv2.imread(str(path / s.depth / f"{k:06d}.png"), cv2.IMREAD_UNCHANGED)
                depth_s += time.process_time() - d0
            k += 1
        cap.release()
        out[s.info.sensor_id] = (time.process_time() - cpu0, k, depth_s)
    return out


def run(path: Path, *, duration_s: float, streams: list[StreamInfo], encoded: bool = False) -> dict[str, Any]:
    """Replay through capture threads and the synchronizer; counts and CPU."""
    period_ns = int(1e9 / FPS)
    sync = Synchronizer([s.sensor_id for s in streams], period_ns=period_ns,
                        streams={s.sensor_id: s for s in streams})
    start_ns = time.monotonic_ns() + 200_000_000  # all five devices share one start
    devices = [ReplayDevice(path, realtime=True, loop=True, sensors=[s.sensor_id], start_ns=start_ns,
                            device_id=f"replay-{s.sensor_id}", encoded=encoded) for s in streams]
    stop = threading.Event()

    def consume() -> None:  # a consumer that keeps up, as the daemon's stage loop must
        while not stop.is_set():
            sync.next(0.2)

    consumer = threading.Thread(target=consume, name="bench-consumer")
    delivered = dict.fromkeys((s.sensor_id for s in streams), 0)

    def sink(frame: Frame) -> int:
        delivered[frame.sensor_id] += 1  # decoded frames, to subtract their decode cost
        return sync.push(frame)

    threads = [CaptureThread(d, sink, start=False) for d in devices]
    consumer.start()
    for t in threads:
        t.start()
    time.sleep(1.0)  # warm-up: first decode, first ticks
    st0, n0 = sync.stats(), dict(delivered)
    cpu0, wall0 = time.process_time(), time.monotonic()
    time.sleep(duration_s)
    cpu1, wall1 = time.process_time(), time.monotonic()
    st1, n1 = sync.stats(), dict(delivered)
    health = {sid: h for t in threads for sid, h in t.health().items()}
    stop.set()
    for t in threads:
        t.stop()
    consumer.join(2)
    wall = wall1 - wall0
    emitted = st1["framesets"] - st0["framesets"]
    incomplete = st1["incomplete"] - st0["incomplete"]
    skipped = st1["dropped_framesets"] - st0["dropped_framesets"]
    p95 = max(v["skew_p95_ms"] or 0.0 for v in st1["sensors"].values())
    p50 = max(v["skew_p50_ms"] or 0.0 for v in st1["sensors"].values())
    return {"wall_s": wall, "cpu_s": cpu1 - cpu0, "framesets": emitted, "incomplete": incomplete,
            "skipped": skipped, "skew_p50_ms": p50, "skew_p95_ms": p95,
            "bad_frames": st1["bad_frames"], "drops": sum(h.drops for h in health.values()),
            "fps_min": min(h.fps for h in health.values()),
            "missing": {sid: v["missing"] - st0["sensors"][sid]["missing"] for sid, v in st1["sensors"].items()},
            "replay_skipped": sum(d.skipped for d in devices),
            "delivered": {sid: n1[sid] - n0[sid] for sid in n1}}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--quick", action="store_true", help="15 s run on a 3 s looping session")
    ap.add_argument("--seconds", type=float, default=None, help="run length (default 60, quick 15)")
    ap.add_argument("--rig", type=Path, default=None, help="rig file stored in the session (default rig)")
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args()
    logging.basicConfig(level=logging.WARNING, format="%(levelname)s %(name)s: %(message)s")
    duration_s = args.seconds or (15.0 if args.quick else 60.0)
    session_s = 3.0 if args.quick else 10.0
    rig = load_rig(args.rig) if args.rig else default_rig()
    with tempfile.TemporaryDirectory(prefix="gazetable-bench-") as tmp:
        path = Path(tmp) / "session"
        t0 = time.monotonic()
        write_synthetic_session(path, streams=STREAMS, duration_s=session_s, rig=rig, seed=args.seed,
                                jitter_ns=2_000_000)
        print(f"session: {session_s:.0f} s x 5 sensors written in {time.monotonic() - t0:.1f} s")
        dec = decode_only(path)
        dec_cpu_s, n = sum(v[0] for v in dec.values()), sum(v[1] for v in dec.values())
        decode_share = dec_cpu_s / session_s  # CPU per second of 30 fps, five-sensor content
        print(f"baseline decode-only: {n} frames in {dec_cpu_s:.2f} CPU s = {decode_share:.1%} of a core "
              f"at 30 fps x 5 sensors ({dec_cpu_s / n * 1e3:.2f} ms/frame)")
        r = run(path, duration_s=duration_s, streams=STREAMS)
        # control: the same pipeline on thumbnail frames, where decoding costs next to nothing,
        # separates what capture+sync itself does from what a CPU-starved decode does
        tiny = [StreamInfo(s.sensor_id, s.role, 64, 40, FPS, s.has_depth) for s in STREAMS]
        write_synthetic_session(Path(tmp) / "tiny", streams=tiny, duration_s=2.0, rig=rig, seed=args.seed,
                                jitter_ns=2_000_000)
        c = run(Path(tmp) / "tiny", duration_s=min(duration_s, 10.0), streams=tiny)
        e = run(path, duration_s=duration_s, streams=STREAMS, encoded=True)
    # decoding inside the run: what the baseline costs for the frames actually decoded
    run_decode_s = sum(r["delivered"][sid] * c / k for sid, (c, k, _) in dec.items())
    enc_depth_s = sum(e["delivered"][sid] * d / k for sid, (_, k, d) in dec.items())
    direct = max(e["cpu_s"] - enc_depth_s, 0.0) / e["wall_s"]
    total_share = r["cpu_s"] / r["wall_s"]
    overhead = max(r["cpu_s"] - run_decode_s, 0.0) / r["wall_s"]
    attempted = r["framesets"] + r["skipped"]
    dropped_share = (r["incomplete"] + r["skipped"]) / attempted if attempted else 1.0
    fps = r["framesets"] / r["wall_s"]
    print(f"run: {r['wall_s']:.1f} s, {r['framesets']} framesets = {fps:.2f}/s (goal 30), "
          f"incomplete {r['incomplete']}, skipped {r['skipped']}, dropped share {dropped_share:.4%} (goal <= 0.1%)")
    print(f"skew |frame - reference|: p50 {r['skew_p50_ms']:.2f} ms, p95 {r['skew_p95_ms']:.2f} ms "
          f"(worst sensor); bad frames {r['bad_frames']}, hand-off drops {r['drops']}, "
          f"slowest sensor {r['fps_min']:.1f} fps; missing per sensor {r['missing']}, "
          f"frames skipped by replay (host too slow) {r['replay_skipped']}")
    print(f"CPU: capture+sync+decode {total_share:.1%} of a core; decode of the {sum(r['delivered'].values())} "
          f"frames delivered {run_decode_s / r['wall_s']:.1%} (full 30 fps: {decode_share:.1%}); overhead "
          f"{overhead:.1%} (goal < 10%); ratio run/decode-only baseline {r['cpu_s'] / max(run_decode_s, 1e-9):.2f}")
    e_att = e["framesets"] + e["skipped"]
    print(f"direct (MJPG handed on encoded, same devices/threads/synchronizer): {e['framesets'] / e['wall_s']:.2f} "
          f"framesets/s, dropped share {(e['incomplete'] + e['skipped']) / max(e_att, 1):.4%}, skew p95 "
          f"{e['skew_p95_ms']:.2f} ms; CPU {e['cpu_s'] / e['wall_s']:.1%} of a core, of which depth PNG decoding "
          f"{enc_depth_s / e['wall_s']:.1%}: capture+sync overhead {direct:.1%} (goal < 10%; by subtraction above "
          f"{overhead:.1%})")
    c_att = c["framesets"] + c["skipped"]
    print(f"control (64x40 frames, same threads and synchronizer): {c['framesets'] / c['wall_s']:.2f} framesets/s, "
          f"dropped share {(c['incomplete'] + c['skipped']) / max(c_att, 1):.4%}, skew p95 {c['skew_p95_ms']:.2f} ms, "
          f"CPU {c['cpu_s'] / c['wall_s']:.1%} of a core")
    load1, _, _ = os.getloadavg()
    print(f"machine: {os.cpu_count()} cores, load average {load1:.1f} during the run (other processes compete)")
    print(json.dumps({"framesets_per_s": round(fps, 3), "dropped_share": round(dropped_share, 6),
                      "skew_p95_ms": round(r["skew_p95_ms"], 3), "decode_share_of_core": round(decode_share, 4),
                      "overhead_share_of_core": round(direct, 4), "overhead_by_subtraction": round(overhead, 4)}))


if __name__ == "__main__":
    main()
