"""One pass of a pre-rendered twin session through the daemon as ``gazetable replay`` wires it.

The stages come from the composition root's own functions (``analysis_stages``, ``open_bus``,
``make_daemon``, ``replay_config``); the only addition is the child's gaze model
(``child_params``). Without real-time pacing the replay is paced by the pipeline
(drivers/pace.py: every FrameSet processed). ``gazetable listen`` in another process records
what the table publishes; a scripted robot (a Zenoh session of its own) publishes the
scenario's cues when the published stream reaches their scene time, and its head pose 10 times
a second of its own clock (the twin's truth where the stream is, its base registered through
the calibrated rig's robot target). Scores come from the store's rows and the published
messages, never the stages.
"""

from __future__ import annotations

import json
import os
import signal
import socket
import subprocess
import sys
import tempfile
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from bench.target_oracle import truth_gaze
from bench.target_truth import SessionTruth

TABLE = "ta"
CHILD = "TA01"
T0_NS = 1_000_000_000  # drivers/twin/session.py: the first capture of a pre-rendered session
CUE_LEAD_S = 0.2  # a cue is announced this much before the stream reaches it (it must precede the look)
POSE_HZ = 10.0


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


@dataclass(slots=True)
class PassResult:
    attention: list[Any]                 # the store's AttentionEstimate rows
    episodes: list[Any]                  # the store's Episode rows
    gaze: list[Any]                      # the store's GazeRay rows
    bus_attention: dict[int, str]        # published: t_ns -> map_target
    bus_episodes: list[dict[str, Any]]
    bus_objects: list[tuple[int, list[dict[str, Any]]]]
    start_ns: int
    wall_s: float
    cpu_s: float
    framesets: int
    sync: dict[str, Any]
    robot_pose: dict[str, int]
    published_cues: int = 0
    published_poses: int = 0
    skipped_frames: int = 0
    handoff_replaced: int = 0
    notes: list[str] = field(default_factory=list)


class Listener:
    """``gazetable listen --json`` on the table's top-level keys, in another process."""

    def __init__(self, endpoint: str) -> None:
        cmd = [sys.executable, "-m", "gazetable", "listen", f"gazetable/{TABLE}/*", "--connect", endpoint, "--json"]
        env = dict(os.environ, DEPTHAI_PROTOCOL="usb", DEPTHAI_TELEMETRY="0")
        self.proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=env)
        self.lines: list[dict[str, Any]] = []
        self.newest_attention_ns: int | None = None
        self.newest_objects: list[dict[str, Any]] = []
        assert self.proc.stderr is not None
        deadline = time.monotonic() + 30
        while time.monotonic() < deadline:
            line = self.proc.stderr.readline()
            if line.startswith("listening on"):
                break
            if not line and self.proc.poll() is not None:
                raise RuntimeError(f"gazetable listen did not start: {self.proc.stderr.read()}")
        self._reader = threading.Thread(target=self._read, daemon=True)
        self._reader.start()

    def _read(self) -> None:
        assert self.proc.stdout is not None
        for line in self.proc.stdout:
            if not line.strip():
                continue
            msg = json.loads(line)
            self.lines.append(msg)
            if msg["key"].endswith("/attention") and isinstance(msg.get("payload"), dict):
                self.newest_attention_ns = int(msg["payload"]["t_ns"])
            elif msg["key"].endswith("/objects") and isinstance(msg.get("payload"), dict):
                self.newest_objects = msg["payload"]["objects"]

    def stop(self) -> list[dict[str, Any]]:
        time.sleep(0.5)  # the last episodes of the stop are on their way
        self.proc.send_signal(signal.SIGINT)
        try:
            self.proc.wait(timeout=15)
        except subprocess.TimeoutExpired:
            self.proc.kill()
            self.proc.wait()
        self._reader.join(timeout=10)
        return self.lines


class ScriptedRobot(threading.Thread):
    """Publishes the scenario's cues and the robot's head poses when the published stream reaches them."""

    def __init__(self, endpoint: str, truth: SessionTruth, *, events: list[Any], rest_true_mm: np.ndarray,
                 rest_rig_mm: np.ndarray | None, progress_ns: Any, start_ns: Any, objects: Any) -> None:
        super().__init__(name="bench-robot", daemon=True)
        self.endpoint, self.truth = endpoint, truth
        self.progress_ns, self.start_ns, self.objects = progress_ns, start_ns, objects
        self.stop_event = threading.Event()
        self.cues = 0
        self.poses = 0
        self.plan = sorted(((e.t_s - CUE_LEAD_S, e) for e in events if e.kind == "cue"), key=lambda p: p[0])
        self.send_poses = rest_rig_mm is not None and bool(np.all(np.isfinite(truth.robot_mm)))
        self.rest_true, self.rest_rig = rest_true_mm, rest_rig_mm

    def published_id(self, target: str, scene_s: float) -> str:
        """The table's id of a scenario target (a tracked object's is its own): as a robot cues,
        by what the table publishes in ``objects``, here the track nearest the object's place."""
        k = min(max(int(round(scene_s * self.truth.fps)), 0), len(self.truth.t_s) - 1)
        where = self.truth.objects[k].get(target)
        tracks = [o for o in self.objects() if o.get("kind") == "object"]
        if where is None or not tracks:
            return target
        d = [float(np.linalg.norm(np.asarray(o["centroid_mm"][:2]) - where[:2])) for o in tracks]
        return str(tracks[int(np.argmin(d))]["object_id"]) if min(d) < 120.0 else target

    def host_ns(self, t_s: float, start_ns: int) -> int:
        """The host time of scene time ``t_s`` (the replay's clock: first capture -> start)."""
        return int(start_ns + T0_NS + round(t_s * 1e9) - self.truth.t0_ns)

    def run(self) -> None:
        import zenoh

        from gazetable.core.types import Cue, RobotPose
        from gazetable.robot.pose import quaternion_wxyz
        from gazetable.service.bus import client_config

        with zenoh.open(client_config([self.endpoint], mode="peer")) as z:
            cue_pub = z.declare_publisher(f"gazetable/{TABLE}/cue")
            pose_pub = z.declare_publisher(f"gazetable/{TABLE}/robot/pose")
            i = 0
            next_pose_s = time.monotonic()
            while not self.stop_event.is_set():
                start, now = self.start_ns(), self.progress_ns()
                if start is None or now is None:
                    self.stop_event.wait(0.02)
                    continue
                scene = (now - start + self.truth.t0_ns - T0_NS) / 1e9
                while i < len(self.plan) and self.plan[i][0] <= scene:
                    e = self.plan[i][1]
                    i += 1
                    cue = Cue(self.host_ns(e.t_s, start), e.who, self.published_id(e.target, scene),
                              f"script-{e.t_s:g}")
                    cue_pub.put(json.dumps(cue.to_dict()).encode())
                    self.cues += 1
                if self.send_poses and time.monotonic() >= next_pose_s:
                    # 10 Hz on the robot's own clock: its head where the stream is now (scene time)
                    next_pose_s += 1.0 / POSE_HZ
                    k = min(max(int(round(scene * self.truth.fps)), 0), len(self.truth.t_s) - 1)
                    pos = self.rest_rig + (self.truth.robot_mm[k] - self.rest_true)
                    pose = RobotPose(time.monotonic_ns(), tuple(float(v) for v in pos),
                                     quaternion_wxyz(self.truth.robot_R[k]), 0.0)
                    pose_pub.put(json.dumps(pose.to_dict()).encode())
                    self.poses += 1
                self.stop_event.wait(0.01)


def run_pass(session: Path, truth: SessionTruth, *, rig_path: Path | None, params: Any, realtime: bool,
             events: list[Any], true_rest_mm: np.ndarray | None, robot_pose: bool = True,
             oracle: frozenset[str] = frozenset(), before_fixes: bool = False) -> PassResult:
    """Replay ``session`` once through the daemon; ``params`` the child's gaze model (None: uncalibrated).

    ``robot_pose``: the scripted robot publishes its head pose (else the rig's point only).
    ``oracle`` (bench/target_oracle.py): ``gaze`` the true gaze instead of perception, ``pose``
    the robot's pose registered through the twin's own robot point instead of the rig's.
    ``before_fixes``: the stages as they were before this benchmark's two fixes (the baseline):
    the posterior's gaze error at the table yaw, seed 002's for every child; saccades decided
    like fixations.
    """
    from gazetable.cli.compose import analysis_stages, make_daemon, replay_config
    from gazetable.cli.run_cmd import open_bus
    from gazetable.core.models import default_data_dir
    from gazetable.service.attention import EventInbox
    from gazetable.service.attention.robot_pose import RobotPoseInput
    from gazetable.service.bus import BusStage
    from gazetable.service.pipeline_spec import bus_stage
    from gazetable.service.config import Config, SessionOptions, ZenohConfig
    from gazetable.service.store import open_store

    endpoint = f"tcp/127.0.0.1:{free_port()}"
    with tempfile.TemporaryDirectory(prefix="gt_target_") as tmp:
        data = Path(tmp)
        (data / "models").symlink_to(default_data_dir() / "models")
        cfg = Config(table_id=TABLE, data_dir=data, rig=rig_path, zenoh=ZenohConfig(mode="peer", listen=[endpoint]),
                     session=SessionOptions(child_code=CHILD))
        cfg = replay_config(cfg, session, realtime=realtime, loop=False)
        rig = cfg.load_rig()
        store = open_store(data)
        bus = listener = robot = None
        try:
            inbox = EventInbox()
            poses = RobotPoseInput.from_rig(rig)
            before = analysis_stages(cfg, rig=rig, store=store, inbox=inbox, robot_pose=poses,
                                     child_params={CHILD: params} if params is not None else None)
            if before_fixes:
                for sp in before:
                    if sp.stage.name == "attention":
                        sp.stage.error_models, sp.stage.saccades = None, None
            holder: dict[str, Any] = {}
            if "gaze" in oracle:
                before = truth_gaze(truth, lambda: holder["d"].devices[0].start_ns)(before)
            bus = open_bus(cfg, store=store, inbox=inbox, robot_pose=poses,
                           session_id=lambda: holder["d"].session_id if "d" in holder else None)
            daemon = make_daemon(cfg, store=store, before=before, sinks=[bus_stage(BusStage(bus))], close_store=False)
            holder["d"] = daemon
            listener = Listener(endpoint)
            bus.wait_for_subscribers("attention", timeout_s=10.0)
            dev = daemon.devices[0]
            rest_rig = np.asarray(rig.targets["robot"].position_mm, dtype=np.float64) if "robot" in rig.targets else None
            if "pose" in oracle:
                rest_rig = true_rest_mm
            robot = ScriptedRobot(endpoint, truth, events=events, rest_true_mm=true_rest_mm,
                                  rest_rig_mm=rest_rig if robot_pose and true_rest_mm is not None else None,
                                  progress_ns=lambda: listener.newest_attention_ns,
                                  objects=lambda: listener.newest_objects,
                                  start_ns=lambda: dev.start_ns if dev.start_ns else None)
            robot.start()
            t0, c0 = time.monotonic(), time.process_time()
            daemon.run()
            wall, cpu = time.monotonic() - t0, time.process_time() - c0
            robot.stop_event.set()
            robot.join(timeout=5)
            lines = listener.stop()
            status = daemon.status()
            sid = daemon.session_id
        finally:
            if robot is not None:
                robot.stop_event.set()
            if bus is not None:
                bus.close()
            store.close()
        with open_store(data, readonly=True) as ro:
            att, eps, gaze = ro.attention(sid), ro.episodes(sid), ro.gaze_samples(sid)
    bus_att = {int(m["payload"]["t_ns"]): m["payload"]["map_target"] for m in lines if m["key"].endswith("/attention")}
    bus_eps = [m["payload"] for m in lines if m["key"].endswith("/episodes")]
    bus_objs = [(int(m["payload"]["t_ns"]), m["payload"]["objects"]) for m in lines if m["key"].endswith("/objects")]
    return PassResult(att, eps, gaze, bus_att, bus_eps, bus_objs, int(dev.start_ns), wall, cpu, daemon.framesets,
                      status["sync"], poses.stats(), robot.cues, robot.poses, int(getattr(dev, "skipped", 0)),
                      int(status["handoff"].get("replaced", 0)))
