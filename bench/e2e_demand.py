"""CPU per FrameSet of the whole pipeline at 30 fps, measured offline (independent of the load).

``bench/end_to_end.py`` measures what a realtime run achieves on this machine, which depends on
how much CPU the other jobs leave. This pass measures what the pipeline *needs*: the same
pre-rendered session is played as fast as possible (``ReplayDevice(realtime=False)``, stamps
still 33 ms apart) through the real synchronizer and the same stages in one thread, so the
5 Hz stages (objects, map, saliency) run at their data-time period exactly as at 30 fps. CPU is
thread CPU per FrameSet: decode (the capture threads' work), the perception half (face ->
selector, plus MediaPipe's native worker threads) and the analysis half (gaze, objects ...
store). The bus is left out (0.5-0.7 ms per FrameSet in the realtime runs).

From these: the cores needed at 30 fps, and the rate two cores could sustain with the two stage
threads (limited by the slower half, or by the total when that exceeds two cores).
"""

from __future__ import annotations

import logging
import os
import tempfile
import threading
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

logger = logging.getLogger("bench.e2e_demand")
FPS = 30.0


@dataclass
class Demand:
    framesets: int
    decode_ms: float  # per FrameSet (five frames)
    perception_ms: float  # face + selector, plus MediaPipe's native threads
    native_ms: float
    analysis_ms: float
    stage_ms: dict[str, float]
    face_cameras_per_frameset: float

    @property
    def cores_at_30(self) -> float:
        return (self.decode_ms + self.perception_ms + self.analysis_ms) * FPS / 1e3

    def two_core_fps(self, *, threads: int = 2) -> float:
        """The rate two cores sustain: the slower stage thread (or the single one when
        ``threads=1``), or the total over two cores."""
        per_fs = self.decode_ms + self.perception_ms + self.analysis_ms
        slowest = max(self.perception_ms, self.analysis_ms) if threads == 2 else self.perception_ms + self.analysis_ms
        return float(min(1e3 / slowest, 2e3 / per_fs))


def _native_cpu_s() -> float:
    """CPU seconds of this process's threads Python does not know (MediaPipe's workers)."""
    own = {t.native_id for t in threading.enumerate() if t.native_id is not None}
    tick = os.sysconf("SC_CLK_TCK")
    total = 0.0
    for tid in os.listdir("/proc/self/task"):
        if int(tid) in own:
            continue
        try:
            with open(f"/proc/self/task/{tid}/stat") as f:
                fields = f.read().rpartition(")")[2].split()
        except OSError:
            continue
        total += (int(fields[11]) + int(fields[12])) / tick
    return total


def thread_cpu_s() -> dict[str, float]:
    """CPU seconds of every OS thread of this process, keyed by its Python thread name
    (``native`` for MediaPipe/Zenoh/OpenCV worker threads that Python does not know)."""
    names = {t.native_id: t.name for t in threading.enumerate()}
    tick = os.sysconf("SC_CLK_TCK")
    out: dict[str, float] = {}
    for tid in os.listdir("/proc/self/task"):
        try:
            with open(f"/proc/self/task/{tid}/stat") as f:
                fields = f.read().rpartition(")")[2].split()
        except OSError:
            continue  # the thread ended meanwhile
        name = names.get(int(tid), "native")
        out[f"{name}#{tid}" if name != "native" else f"native#{tid}"] = (int(fields[11]) + int(fields[12])) / tick
    return out


def cpu_by_group(t0: dict[str, float], t1: dict[str, float]) -> dict[str, float]:
    """CPU seconds per thread group between two :func:`thread_cpu_s` snapshots."""
    out: dict[str, float] = {}
    for key, v in t1.items():
        group = key.split("#")[0]
        group = "capture" if group.startswith("capture") else group
        out[group] = out.get(group, 0.0) + v - t0.get(key, 0.0)
    return dict(sorted(out.items(), key=lambda kv: -kv[1]))


def measure(session: Path, *, rig_path: str | None, framesets: int, warmup: int = 30,
            selector: bool = True) -> Demand:
    """Run ``warmup + framesets`` FrameSets of ``session`` offline; CPU of the last ``framesets``."""
    from gazetable.cli.compose import analysis_stages
    from gazetable.core.models import default_data_dir
    from gazetable.drivers.replay import ReplayDevice
    from gazetable.service.attention import EventInbox
    from gazetable.service.config import Config
    from gazetable.service.pipeline import Pipeline, StoreStage
    from gazetable.service.pipeline_spec import PERCEPTION, PipelineSpec
    from gazetable.service.store import open_store
    from gazetable.service.synchronizer import Synchronizer

    import end_to_end as e2e

    with tempfile.TemporaryDirectory(prefix="gt_demand_") as tmp:
        data = Path(tmp)
        (data / "models").symlink_to(default_data_dir() / "models")
        cfg = Config(table_id="bench", data_dir=data, rig=Path(rig_path) if rig_path else None)
        rig = cfg.load_rig()
        store = open_store(data)
        try:
            spec = PipelineSpec(tuple(analysis_stages(cfg, rig=rig, store=store, inbox=EventInbox())))
            stages: list[Any] = [s.stage for s in spec.stages]  # with the periods the spec gives them
            perception = {s.name for s in spec.stages if s.thread == PERCEPTION}
            if stages[0].checks is not None:  # the selector's checks inline: their CPU counts in the face stage
                stages[0].checks.close()
                stages[0].checks = None
            if not selector:
                sel = e2e._all_cameras_selector(stages[0].selector)
                stages[0].selector = sel
                stages[1].selector = sel
            pipe = Pipeline([*stages, StoreStage(store)], rig=rig)
            sid = store.start_session(table_id="bench", child_code="E2E01", config={}, rig={})
            dev = ReplayDevice(session, realtime=False, loop=True, depth_cache=True)
            dev.open()
            ids = [s.sensor_id for s in dev.streams()]
            # Played faster than real time, the stamps run ahead of (and, after a slow first frame,
            # behind) the host clock: only the data clock may decide a FrameSet here.
            sync = Synchronizer(ids, period_ns=int(1e9 / FPS), streams={s.sensor_id: s for s in dev.streams()},
                                host_slack_ns=10**15)
            done, decode_ns, runs = 0, 0, 0
            marks: dict[str, Any] = {}
            while done < warmup + framesets:
                if done == warmup and "cpu0" not in marks:
                    marks.update(cpu0={k: (v.cpu_ns, v.calls) for k, v in pipe.stats.items()},
                                 native0=_native_cpu_s(), decode0=decode_ns, runs0=runs)
                c0 = time.thread_time_ns()
                for f in dev.read(1.0):
                    sync.push(f)
                decode_ns += time.thread_time_ns() - c0
                while (fs := sync.next(timeout_s=0.0)) is not None and done < warmup + framesets:
                    ctx = pipe.run(fs, session_id=sid, child_code="E2E01")
                    runs += len(ctx.camera_run.ran) if ctx.camera_run is not None else 0
                    done += 1
            native_s = _native_cpu_s() - marks["native0"]
            dev.close()
            pipe.close()
        finally:
            store.close()
    stage_ms = {k: (v.cpu_ns - marks["cpu0"][k][0]) / framesets / 1e6 for k, v in pipe.stats.items()}
    native_ms = native_s * 1e3 / framesets
    perception_ms = sum(stage_ms[k] for k in perception if k in stage_ms) + native_ms
    analysis = sum(v for k, v in stage_ms.items() if k not in perception)
    return Demand(framesets=framesets, decode_ms=(decode_ns - marks["decode0"]) / framesets / 1e6,
                  perception_ms=perception_ms, native_ms=native_ms, analysis_ms=analysis, stage_ms=stage_ms,
                  face_cameras_per_frameset=(runs - marks["runs0"]) / framesets)


def report(label: str, d: Demand) -> None:
    stages = ", ".join(f"{k} {v:.1f}" for k, v in d.stage_ms.items() if v >= 0.05)
    print(f"[{label}] offline CPU per FrameSet ({d.framesets} FrameSets, 30 fps data time): "
          f"decode {d.decode_ms:.1f} ms, "
          f"perception {d.perception_ms:.1f} ms (MediaPipe native {d.native_ms:.1f}), analysis {d.analysis_ms:.1f} ms; "
          f"face cameras run per FrameSet {d.face_cameras_per_frameset:.2f}")
    print(f"[{label}]   stages (ms CPU): {stages}")
    print(f"[{label}]   needs {d.cores_at_30:.2f} cores at 30 fps; two cores with the two stage threads "
          f"sustain {d.two_core_fps():.1f} fps (one stage thread: {d.two_core_fps(threads=1):.1f})")
