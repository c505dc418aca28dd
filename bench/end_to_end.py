"""End-to-end: a pre-rendered twin session replayed at 30 fps through the real daemon wiring.

Five sensors (3 face cameras 1280x720 MJPG, 2 depth units 640x400 colour + 16-bit PNG depth)
are replayed in real time by ``ReplayDevice`` into the daemon that ``gazetable run`` builds
(capture threads, synchronizer, face -> selector -> gaze -> objects -> map -> attention ->
episodes -> store -> bus). A subscriber in ANOTHER process stamps every attention message on
arrival with ``time.monotonic_ns()`` (one clock for all processes on a Linux host); latency is
that stamp minus the capture time (``Frame.t_ns``) of the face frame the gaze ray was measured
in (the selected camera's; the earliest frame of the FrameSet when none was selected): how old
"where the child looks" is when the robot hears it. Beside it, the latency from the earliest
frame of the FrameSet (any sensor), the previous definition, which also counts how old the
depth and side-camera frames that went with it are. ``--sync-baseline`` adds a run with the
synchronizer waiting for every sensor (the policy before the reference-camera one). The same run with the selector off (face stage on all
three cameras every FrameSet) is the baseline of the ratio.

Last line: JSON with ``fps``, ``dropped_share``, ``latency_p95_ms``, ``latency_p99_ms``,
``selector_off_fps``.
"""

from __future__ import annotations

import os

os.environ["DEPTHAI_PROTOCOL"] = "usb"
os.environ["DEPTHAI_TELEMETRY"] = "0"
os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")  # as the service's entry point (gazetable.cli)

import argparse  # noqa: E402
import array  # noqa: E402
import json  # noqa: E402
import logging  # noqa: E402
import socket  # noqa: E402
import sys  # noqa: E402
import tempfile  # noqa: E402
import threading  # noqa: E402
import time  # noqa: E402
from dataclasses import dataclass, field  # noqa: E402
from pathlib import Path  # noqa: E402
from typing import Any, Callable  # noqa: E402

import numpy as np  # noqa: E402

import e2e_breakdown  # noqa: E402
from e2e_subscriber import Subscriber  # noqa: E402
from gc_pauses import GcPauses  # noqa: E402
import e2e_demand  # noqa: E402  (bench/ is on the path: run as a script, or by soak.py)

logger = logging.getLogger("bench.end_to_end")
FPS = 30.0


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def load_bench_rig(rig_path: str | None) -> Any:
    from gazetable.core.rig import default_rig, load_rig

    return load_rig(Path(rig_path)) if rig_path else default_rig()


def pre_rendered(scenario: str, *, rig: Any, seed: int, seconds: float) -> Path:
    """The cached twin render (rendered once per scenario/rig/seed/length)."""
    from gazetable.core.progress import Progress
    from gazetable.drivers.twin.session import cached_session

    t0 = time.monotonic()
    with Progress(f"rendering twin scenario {scenario} (cached for later runs)", log=logger) as bar:
        path = cached_session(scenario, rig=rig, seed=seed, seconds=seconds, fps=FPS, progress=bar.update)
    from gazetable.drivers.replay import ReplayDevice

    dev = ReplayDevice(path, realtime=False, depth_cache=True)  # builds the raw depth caches once
    dev.open()
    dev.close()
    logger.info("twin session %s ready in %.1f s", path, time.monotonic() - t0)
    return path


# -- the daemon, wired like `gazetable run` ------------------------------------------------------
@dataclass
class RunResult:
    seconds: float
    fps: float
    expected: int
    processed: int
    complete: int
    dropped_share: float
    latency_ms: dict[str, float]  # from the selected face frame's capture
    received: int
    stages: dict[str, dict[str, Any]]
    process_cpu_share: float
    thread_cpu_share: dict[str, float] = field(default_factory=dict)
    cores_needed: float = float("nan")  # CPU demand at the full 30 fps, whatever the load let us run
    sync: dict[str, Any] = field(default_factory=dict)
    breakdown: dict[str, dict[str, float]] = field(default_factory=dict)  # ms per latency segment
    map_age_ms: dict[str, float] = field(default_factory=dict)  # objects/map snapshot age seen by attention
    latency_earliest_ms: dict[str, float] = field(default_factory=dict)  # from the FrameSet's earliest frame
    gc: dict[str, dict[str, float]] = field(default_factory=dict)  # cyclic-GC pauses in the measured window


def _all_cameras_selector(sel: Any) -> Any:
    """A selector that runs the face stage on every available camera (the 'selector off' baseline)."""
    from gazetable.service.perception.selector import CameraPlan, CameraSelector, ExtraCameras

    class AllCameras(CameraSelector):
        def cameras_to_run(self, available: tuple[str, ...] | list[str], *, t_ns: int | None = None) -> CameraPlan:
            return CameraPlan([s for s in self.sensor_ids if s in available])

        def extra_cameras(self, faces: Any, predicted_deg: Any, available: Any, *, holding: bool = False,
                          can_defer: bool = False) -> ExtraCameras:
            return ExtraCameras([])
    return AllCameras(sel.sensor_ids, check_period=sel.check_period, frontal_limit_deg=dict(sel.frontal_limit_deg))


def sensor_devices(session: Path, *, lead_s: float = 2.0, depth_cache: bool = True, encoded: bool = True) -> list[Any]:
    """One looping realtime replay per sensor, like the rig's five USB devices: each gets its own
    capture thread (and decodes its own MJPG there), all on one start time so they stay aligned.

    ``depth_cache``: depth comes raw from a memory map, as from a real OAK, not from PNG inflate
    (a replay-only cost of ~4 ms per depth frame); False measures the PNG path. ``encoded``: MJPG
    frames handed on undecoded, decoded by the stage that looks at them (as ``gazetable run``
    wires a replay; a webcam in raw mode does the same); False decodes all in the capture threads.
    """
    from gazetable.drivers.replay import ReplayDevice
    from gazetable.drivers.session_format import read_manifest

    start_ns = time.monotonic_ns() + int(lead_s * 1e9)  # after the stages and bus are up
    devices = [ReplayDevice(session, realtime=True, loop=True, sensors=[s.info.sensor_id], start_ns=start_ns,
                            device_id=f"replay:{s.info.sensor_id}", depth_cache=depth_cache, encoded=encoded)
               for s in read_manifest(session).streams]
    return devices


def run_daemon(session: Path, *, rig_path: str | None, seconds: float, warmup_s: float, selector: bool = True,
               depth_cache: bool = True, heavy_period_s: float | None = None, mapping_thread: bool = True,
               spec: dict[str, Any] | None = None, inline_checks: bool = False, encoded: bool = True,
               records: bool = True, mp_direct: bool = True,
               sample: Callable[[float], None] | None = None, sample_period_s: float = 1.0) -> RunResult:
    """Serve the looped replay of ``session`` for ``warmup_s + seconds``; measure the last ``seconds``.

    ``spec``: :class:`PipelineSpec` options of an alternative spec (its defaults are the
    product's); ``mapping_thread=False``: the mapping stages inline in the analysis thread;
    ``heavy_period_s``: the objects and map stages' period. ``sample(elapsed_s)`` (soak) is
    called every ``sample_period_s`` from a helper thread.
    """
    import dataclasses

    from gazetable.cli.compose import analysis_stages, make_daemon, pipeline_for, replay_config
    from gazetable.cli.run_cmd import open_bus
    from gazetable.core.models import default_data_dir
    from gazetable.service.attention import EventInbox
    from gazetable.service.bus import BusStage
    from gazetable.service.bus.config import TableKeys
    from gazetable.service.config import Config, SessionOptions, ZenohConfig
    from gazetable.service.perception import landmarker
    from gazetable.service.pipeline_spec import ANALYSIS, MAPPING, bus_stage
    from gazetable.service.store import open_store

    landmarker.DIRECT_CALL = mp_direct  # read as each camera's landmarker is built

    port = _free_port()
    endpoint = f"tcp/127.0.0.1:{port}"
    with tempfile.TemporaryDirectory(prefix="gt_e2e_") as tmp:
        data = Path(tmp)
        (data / "models").symlink_to(default_data_dir() / "models")  # the verified landmarker, not a copy
        cfg = Config(table_id="bench", data_dir=data, rig=Path(rig_path) if rig_path else None,
                     zenoh=ZenohConfig(mode="peer", listen=[endpoint]), session=SessionOptions(child_code="E2E01"))
        cfg = replay_config(cfg, session, realtime=True, loop=True)
        rig = cfg.load_rig()
        store = open_store(data)
        bus = None
        sub: Subscriber | None = None
        try:
            inbox = EventInbox()
            before = analysis_stages(cfg, rig=rig, store=store, inbox=inbox)
            if heavy_period_s is not None:  # objects and map update period (None: as wired)
                before = [dataclasses.replace(s, period_s=heavy_period_s or None) if s.name in ("objects", "map") else s
                          for s in before]
            face, sel_stage = before[0].stage, before[1].stage
            if inline_checks and face.checks is not None:  # the selector's checks in the perception thread
                face.checks.close()
                face.checks = None
            if not selector:
                sel = _all_cameras_selector(face.selector)
                face.selector = sel
                sel_stage.selector = sel
            holder: dict[str, Any] = {}
            bus = open_bus(cfg, store=store, inbox=inbox,
                           session_id=lambda: holder["d"].session_id if "d" in holder else None)
            pipeline = pipeline_for(store=store, before=before, sinks=[bus_stage(BusStage(bus))], **(spec or {}))
            if not mapping_thread:
                pipeline = pipeline.with_thread(MAPPING, ANALYSIS)
            daemon = make_daemon(cfg, devices=sensor_devices(session, depth_cache=depth_cache, encoded=encoded),
                                 store=store, spec=pipeline, close_store=False)
            holder["d"] = daemon
            sub = Subscriber(endpoint, TableKeys("bench").attention, data / "recv.npy")  # after the bus listens
            sub.wait_ready()
            capture: dict[int, int] = {}  # t_ref_ns -> earliest Frame.t_ns of that FrameSet
            capture_face: dict[int, int] = {}  # t_ref_ns -> Frame.t_ns of the selected face frame
            stamps: dict[int, dict[str, int]] = {}  # t_ref_ns -> the context's monotonic stamps
            map_age: list[float] = []
            # one int64 per FrameSet (done time, negative when incomplete): the rate and drops
            done_ns = array.array("q")

            def on_frameset(ctx: Any) -> None:
                fs = ctx.frameset
                # The latency records cost ~1.3 kB per FrameSet (128 MiB an hour at 30 fps): a soak
                # measuring the daemon's memory runs without them (records=False)
                if fs.frames and records:
                    capture[fs.t_ref_ns] = min(f.t_ns for f in fs.frames.values())
                    face = fs.frames.get(ctx.selected_sensor) if ctx.selected_sensor else None
                    capture_face[fs.t_ref_ns] = face.t_ns if face is not None else capture[fs.t_ref_ns]
                    stamps[fs.t_ref_ns] = dict(ctx.stamps_ns)
                    if ctx.map_age_ms is not None:
                        map_age.append(ctx.map_age_ms)
                done_ns.append(time.monotonic_ns() if not fs.missing else -time.monotonic_ns())
            daemon.on_frameset = on_frameset
            marks: dict[str, Any] = {}

            gcp = GcPauses()

            def at_warmup() -> None:
                if records:
                    gcp.start()
                marks["t0"] = time.monotonic_ns()
                marks["cpu0"] = time.process_time_ns()
                marks["n0"] = len(done_ns)
                marks["stats0"] = {k: (v.calls, v.cpu_ns, v.wall_ns) for k, v in daemon.pipeline.stats.items()}
                marks["sync0"] = daemon.synchronizer.stats()
                marks["handoff0"] = daemon.status()["handoff"]
                marks["threads0"] = e2e_demand.thread_cpu_s()
                marks["skipped0"] = sum(getattr(d, "skipped", 0) for d in daemon.devices)
            def at_end() -> None:  # before the stop joins the threads, so their CPU is still readable
                marks["t1"], marks["cpu1"] = time.monotonic_ns(), time.process_time_ns()
                gcp.stop()
                marks["n1"] = len(done_ns)
                marks["threads1"] = e2e_demand.thread_cpu_s()
                marks["skipped1"] = sum(getattr(d, "skipped", 0) for d in daemon.devices)
                marks["n_devices"] = len(daemon.devices)
                marks["handoff1"] = daemon.status()["handoff"]
                marks["sync1"] = daemon.synchronizer.stats()
                stop_sampling.set()  # the soak's last sample is of the running daemon, not its stop
            stop_sampling = threading.Event()
            timer = threading.Timer(warmup_s, at_warmup)
            timer.start()
            end_timer = threading.Timer(warmup_s + seconds - 0.05, at_end)
            end_timer.start()
            if sample is not None:
                t_start = time.monotonic()

                def sampler() -> None:
                    while not stop_sampling.wait(sample_period_s):
                        sample(time.monotonic() - t_start)
                threading.Thread(target=sampler, name="bench-sampler", daemon=True).start()
            try:
                code = daemon.run(duration_s=warmup_s + seconds)
            finally:
                timer.cancel()
                end_timer.cancel()
                stop_sampling.set()
            if code != 0 or "t1" not in marks:
                raise RuntimeError(f"daemon stopped early (exit {code}): {daemon.stop_reason}")
        finally:
            landmarker.DIRECT_CALL = True
            if bus is not None:
                bus.close()
            store.close()
            rows = sub.stop() if sub is not None else np.zeros((0, 2), np.int64)
        res = _result(marks, done_ns, capture_face, rows, daemon)
        res.latency_earliest_ms = _percentiles(capture, rows, marks["t0"], marks["t1"])
        res.gc = gcp.summary()
        res.breakdown = e2e_breakdown.breakdown(rows.tolist(), stamps, capture_face, window_ns=(marks["t0"], marks["t1"]),
                                                stage_names=[s.name for s in daemon.pipeline.stages])
        ages = np.asarray(map_age, float)
        res.map_age_ms = ({"p50": float(np.percentile(ages, 50)), "p95": float(np.percentile(ages, 95))}
                          if ages.size else {})
        return res


def _percentiles(capture: dict[int, int], rows: np.ndarray, t0: int, t1: int) -> dict[str, float]:
    """p50/p95/p99/max (ms) of subscriber arrival minus ``capture[t_ref]`` over captures in [t0, t1]."""
    lat = np.asarray([(recv - capture[t_ref]) / 1e6 for t_ref, recv in rows.tolist()
                      if t_ref in capture and t0 <= capture[t_ref] <= t1], float)
    pct = {f"p{p}": float(np.percentile(lat, p)) if lat.size else float("nan") for p in (50, 95, 99)}
    pct["max"] = float(lat.max()) if lat.size else float("nan")
    pct["n"] = float(lat.size)
    return pct


def _result(marks: dict[str, Any], done_ns: Any, capture: dict[int, int], rows: np.ndarray,
            daemon: Any) -> RunResult:
    t0, t1, cpu1 = marks["t0"], marks["t1"], marks["cpu1"]
    span_s = (t1 - t0) / 1e9
    window = done_ns[marks["n0"]:marks["n1"]]
    processed = len(window)
    complete = sum(1 for d in window if d > 0)
    expected = int(round(span_s * FPS))
    # Dropped: slots of the window that never became a complete FrameSet (late, skipped, partial).
    dropped = max(0, expected - complete)
    pct = _percentiles(capture, rows, t0, t1)
    stages = {}
    for name, st in daemon.pipeline.stats.items():
        c0, cpu0, w0 = marks["stats0"][name]
        n = max(1, st.calls - c0)
        stages[name] = {"calls": st.calls - c0, "cpu_ms_mean": (st.cpu_ns - cpu0) / n / 1e6,
                        "wall_ms_mean": (st.wall_ns - w0) / n / 1e6,
                        "cpu_share": (st.cpu_ns - cpu0) / max(1, t1 - t0), "errors": st.errors}
    sync1 = marks["sync1"]
    sync = {k: sync1[k] - marks["sync0"][k]
            for k in ("framesets", "complete", "dropped_framesets", "superseded", "bad_frames", "reused_frames",
                      "reference_changes")}
    # contexts the analysis thread had no time for (replaced in the one-slot handoff)
    sync["handoff_replaced"] = marks["handoff1"]["replaced"] - marks["handoff0"]["replaced"]
    threads = {k: v / span_s for k, v in e2e_demand.cpu_by_group(marks["threads0"], marks["threads1"]).items()}
    decoded = max(1, marks["n_devices"] * expected - (marks["skipped1"] - marks["skipped0"]))
    pipeline_ms = sum(st["cpu_ms_mean"] for st in stages.values())
    # capture scales with frames decoded, the stage loop and its native helpers with framesets run
    cores = (threads.get("capture", 0.0) * span_s / decoded * marks["n_devices"] * FPS
             + (pipeline_ms / 1e3 + (threads.get("native", 0.0) + threads.get("face-check", 0.0)) * span_s
                / max(1, processed)) * FPS)
    return RunResult(seconds=span_s, fps=processed / span_s, expected=expected, processed=processed,
                     complete=complete, dropped_share=dropped / max(1, expected), latency_ms=pct, received=int(pct["n"]),
                     stages=stages, process_cpu_share=(cpu1 - marks["cpu0"]) / max(1, t1 - t0), sync=sync,
                     thread_cpu_share=threads, cores_needed=cores)


# (argument, label, run_daemon keywords): the daemon with one of the third session's latency
# changes undone, for the ratio against the default wiring in the same process
ABLATIONS: tuple[tuple[str, str, dict[str, Any]], ...] = (
    ("sync_baseline", "the synchronizer waiting for every sensor", {"spec": {"sync_wait_for": "all"}}),
    ("decode_baseline", "every frame decoded in its capture thread", {"encoded": False}),
    ("checks_baseline", "the selector's checks inline", {"inline_checks": True}),
    ("freeze_baseline", "no GC heap freeze", {"spec": {"gc_freeze": False}}),
    ("nice_mapping", "the mapping thread at nice +10", {"spec": {"nice": {"mapping": 10}}}),
    ("mp_api_baseline", "the landmarker through mediapipe's public API", {"mp_direct": False}),
    ("backlog1_baseline", "a synchronizer backlog of 1 FrameSet", {"spec": {"sync_backlog": 1}}),
    ("map_before_baseline", "the mapping thread handed each FrameSet before attention",
     {"spec": {"map_after_analysis": False}}),
)


def load_average() -> str:
    return " ".join(f"{x:.2f}" for x in os.getloadavg())


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="short runs (< 60 s on a warm cache)")
    ap.add_argument("--scenario", default="demo", help="twin scenario (demo or gaze_eval)")
    ap.add_argument("--rig", default=None, help="rig TOML (default: the embedded rig)")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--seconds", type=float, default=None, help="measured seconds per run (default 600; quick 15)")
    ap.add_argument("--render-seconds", type=float, default=20.0, help="length of the pre-rendered loop")
    ap.add_argument("--no-baseline", action="store_true", help="skip the selector-off run")
    ap.add_argument("--demand-framesets", type=int, default=None,
                    help="FrameSets of the offline CPU-demand pass (default 300, selector on and off; "
                         "quick 90, on only; 0 = skip)")
    ap.add_argument("--heavy-period-s", type=float, default=None,
                    help="objects/map update period (default: as gazetable wires it; 0 = every frameset)")
    ap.add_argument("--mapping-baseline", action="store_true",
                    help="also run with objects + map inline in the analysis thread (before the third thread)")
    for flag, label, _change in ABLATIONS:
        ap.add_argument(f"--{flag.replace('_', '-')}", action="store_true", help=f"also run with {label}")
    ap.add_argument("--png-depth", action="store_true", help="decode depth PNGs every frame (no raw depth cache)")
    a = ap.parse_args(argv)
    logging.basicConfig(level=logging.WARNING, format="%(levelname)s %(name)s: %(message)s")
    seconds = a.seconds if a.seconds is not None else (12.0 if a.quick else 600.0)
    warmup_s = 4.0 if a.quick else 10.0
    rig = load_bench_rig(a.rig)
    session = pre_rendered(a.scenario, rig=rig, seed=a.seed, seconds=a.render_seconds)
    print(f"end-to-end: scenario {a.scenario} seed {a.seed}, {a.render_seconds:.0f} s render looped, "
          f"{seconds:.0f} s measured after {warmup_s:.0f} s warm-up; load average {load_average()}; "
          f"{os.cpu_count()} cores")
    n_demand = a.demand_framesets if a.demand_framesets is not None else (90 if a.quick else 300)
    if n_demand > 0:  # what the pipeline needs, whatever the load leaves it (bench/e2e_demand.py)
        for label, sel_on in (("selector on", True), ("selector off", False))[:1 if a.no_baseline or a.quick else 2]:
            e2e_demand.report(label, e2e_demand.measure(session, rig_path=a.rig, framesets=n_demand, selector=sel_on))
        print(f"load average after the demand pass: {load_average()}")
    on = run_daemon(session, rig_path=a.rig, seconds=seconds, warmup_s=warmup_s, selector=True,
                    depth_cache=not a.png_depth, heavy_period_s=a.heavy_period_s)
    e2e_breakdown.report_run("selector on", on)
    print(f"load average after run: {load_average()}")
    if a.mapping_baseline:
        inline = run_daemon(session, rig_path=a.rig, seconds=seconds, warmup_s=warmup_s, selector=True,
                            depth_cache=not a.png_depth, heavy_period_s=a.heavy_period_s, mapping_thread=False)
        e2e_breakdown.report_run("mapping inline", inline)
        print(f"ratio mapping thread/inline: p95 latency {on.latency_ms['p95'] / max(1e-9, inline.latency_ms['p95']):.2f}x, "
              f"fps {on.fps / max(1e-9, inline.fps):.2f}x; load average {load_average()}")
    for flag, label, change in ABLATIONS:  # one run per asked-for ablation, ratios against the default
        if getattr(a, flag):
            alt = run_daemon(session, rig_path=a.rig, seconds=seconds, warmup_s=warmup_s, selector=True,
                             depth_cache=not a.png_depth, heavy_period_s=a.heavy_period_s, **change)
            e2e_breakdown.report_run(label, alt)
            print(f"ratio default/{label}: p95 latency {on.latency_ms['p95'] / max(1e-9, alt.latency_ms['p95']):.2f}x, "
                  f"p50 {on.latency_ms['p50'] / max(1e-9, alt.latency_ms['p50']):.2f}x, fps {on.fps / max(1e-9, alt.fps):.2f}x, "
                  f"CPU demand {on.cores_needed / max(1e-9, alt.cores_needed):.2f}x, dropped {100 * on.dropped_share:.2f} "
                  f"vs {100 * alt.dropped_share:.2f} %; load average {load_average()}")
    off_fps = float("nan")
    if not a.no_baseline:
        off = run_daemon(session, rig_path=a.rig, seconds=seconds, warmup_s=warmup_s, selector=False,
                         depth_cache=not a.png_depth, heavy_period_s=a.heavy_period_s)
        e2e_breakdown.report_run("selector off", off)
        off_fps = off.fps
        face_ratio = off.stages["face"]["cpu_ms_mean"] / max(1e-9, on.stages["face"]["cpu_ms_mean"])
        print(f"ratio selector on/off: fps {on.fps / max(1e-9, off.fps):.2f}x, face-stage CPU per frameset "
              f"{face_ratio:.2f}x less with the selector; load average {load_average()}")
    print(json.dumps({"fps": round(on.fps, 3), "dropped_share": round(on.dropped_share, 5),
                      "latency_p95_ms": round(on.latency_ms["p95"], 2), "latency_p99_ms": round(on.latency_ms["p99"], 2),
                      "selector_off_fps": round(off_fps, 3),
                      "latency_p95_ms_from_earliest_frame": round(on.latency_earliest_ms["p95"], 2)}))
    return 0


if __name__ == "__main__":
    sys.exit(main())
