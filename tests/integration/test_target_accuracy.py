"""What the child looks at, end to end, on a session_mix clip rendered here (a clean clone has no
cache): ``gazetable replay --fast --bus`` in its own process, ``gazetable listen`` in another,
the store's rows and the published messages scored against the twin's truth (bench/target_score.py).
The daemon is uncalibrated and on the twin's own rig: the figure guards the wiring (it must beat
half the benchmark's goal), the benchmark measures the product. Also: the held-out face renders
with child proportions and the face stage finds it."""

from __future__ import annotations

import dataclasses
import os
import subprocess
import sys
import threading
import time
from pathlib import Path
from typing import Any

import pytest

from bench.target_score import frame_index, score_frames, solve_start_ns, track_names
from bench.target_truth import load_truth
from gazetable.core.models import model_path
from gazetable.core.rig import default_rig
from gazetable.drivers.twin.head import HELD_OUT_IDENTITY
from gazetable.drivers.twin.scenario import load_scenario
from gazetable.drivers.twin.session import render_session
from gazetable.service.store import open_store
from tests.integration.bus_helpers import collect_lines, free_port, start_listener
from tests.procs import communicate_or_diagnose

SECONDS = 5.0  # red box, the robot, the green cup: 150 FrameSets of five sensors
TABLE = "tacc"
GOAL = 0.92  # bench/target_accuracy.py's frame-accuracy goal
ENV = dict(os.environ, DEPTHAI_PROTOCOL="usb", DEPTHAI_TELEMETRY="0")


@pytest.fixture(scope="module")
def replayed(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Any]:
    model = model_path()
    if not model.is_file():
        pytest.skip(f"face model {model} not installed (run `gazetable models fetch`)")
    tmp = tmp_path_factory.mktemp("target")
    rig = default_rig()
    session = render_session("session_mix", tmp / "session", rig=rig, seed=0, seconds=SECONDS, with_ids=False)
    (tmp / "data").mkdir()
    (tmp / "data" / "models").symlink_to(model.parent, target_is_directory=True)
    ep = f"tcp/127.0.0.1:{free_port()}"
    cfg = tmp / "cfg.toml"
    cfg.write_text(f'table_id = "{TABLE}"\ndata_dir = "{tmp / "data"}"\n[zenoh]\nlisten = ["{ep}"]\n'
                   f'[session]\nchild_code = "CI01"\n', encoding="utf-8")
    listener = start_listener(f"gazetable/{TABLE}/*", ep, count=0, timeout_s=170.0)
    lines: list[dict[str, Any]] = []
    reader = threading.Thread(target=collect_lines, args=(listener, lines), daemon=True)
    reader.start()
    t0 = time.monotonic()
    daemon = subprocess.Popen([sys.executable, "-m", "gazetable", "replay", str(session), "--fast", "--bus",
                               "--config", str(cfg), "--seconds", "150"], stdout=subprocess.DEVNULL,
                              stderr=subprocess.PIPE, text=True, env=ENV)
    try:
        _, err = communicate_or_diagnose(daemon, timeout_s=170, what="gazetable replay --fast --bus")
    finally:
        if daemon.poll() is None:
            daemon.kill()
    wall = time.monotonic() - t0
    time.sleep(1.0)  # the last episodes on their way
    listener.terminate()
    listener.wait(timeout=15)
    reader.join(timeout=10)
    with open_store(tmp / "data", readonly=True) as store:
        sid = store.list_sessions()[0]["id"]
        att, eps = store.attention(sid), store.episodes(sid)
    events = list(load_scenario("session_mix", rig=rig).events)
    return {"rc": daemon.returncode, "log": err, "lines": lines, "attention": att, "episodes": eps,
            "truth": load_truth(session, scenario_events=events), "rig": rig, "wall_s": wall}


def test_every_frameset_is_processed_and_what_is_published_is_what_is_stored(replayed: dict[str, Any]) -> None:
    assert replayed["rc"] == 0, replayed["log"][-4000:]
    truth, att = replayed["truth"], replayed["attention"]
    start = solve_start_ns(truth, [a.t_ns for a in att])
    index = frame_index(truth, start)
    frames = sorted(index[int(a.t_ns)] for a in att if int(a.t_ns) in index)
    assert frames == list(range(len(truth.t_s)))  # paced by the pipeline: none superseded, none skipped
    stored = {int(a.t_ns): a.map_target for a in att}
    bus = {int(m["payload"]["t_ns"]): m["payload"]["map_target"] for m in replayed["lines"]
           if m["key"].endswith("/attention")}
    assert len(bus) >= 0.5 * len(stored)  # the listener joins while the replay starts
    assert all(stored.get(t) == m for t, m in bus.items())
    published = [(m["payload"]["kind"], m["payload"]["start_ns"]) for m in replayed["lines"] if m["key"].endswith("/episodes")]
    assert published and set(published) <= {(e.kind, e.start_ns) for e in replayed["episodes"]}


def test_frame_accuracy_beats_half_the_goal(replayed: dict[str, Any]) -> None:
    truth, att = replayed["truth"], replayed["attention"]
    index = frame_index(truth, solve_start_ns(truth, [a.t_ns for a in att]))
    objects = [(int(m["payload"]["t_ns"]), m["payload"]["objects"]) for m in replayed["lines"]
               if m["key"].endswith("/objects")]
    names = track_names(truth, objects, index)
    assert {"red_box", "green_cup"} <= set(names.values())  # the objects stage found the toys
    poses = {sid: s.T_table_sensor for sid, s in replayed["rig"].sensors.items()}
    sc = score_frames(truth, att, index, names, camera_poses=poses)
    assert sc.n == len(truth.t_s) and sc.no_output == 0
    assert sc.accuracy > GOAL / 2, (sc.accuracy, sorted(sc.confusion.items(), key=lambda kv: -kv[1])[:8])
    assert sc.recalls().get("robot", 0.0) > 0.5  # eye contact with the robot is seen


def test_held_out_face_with_child_proportions_renders_and_is_found() -> None:
    model = model_path()
    if not model.is_file():
        pytest.skip(f"face model {model} not installed")
    from gazetable.core.types import Frame, FrameSet
    from gazetable.drivers.twin.world import TwinWorld
    from gazetable.service.perception import build_perception_stages
    from gazetable.service.stage import FrameContext

    rig = default_rig()
    sc = dataclasses.replace(load_scenario("session_mix", rig=rig), identity=HELD_OUT_IDENTITY)
    world = TwinWorld(sc, rig=rig, seed=2, sensor_ids=["face_centre", "face_left", "face_right"], with_ids=False)
    stages = build_perception_stages(rig)
    try:
        found = 0
        for k, t in enumerate((1.0, 3.0, 9.0)):  # the red box, the robot, the therapist (head turned 40 deg)
            renders = world.render(t)
            assert renders[0].truth["head"] is not None and world.renderer.head.identity == HELD_OUT_IDENTITY
            t_ns = int(t * 1e9)
            fs = FrameSet(k, t_ns, {r.sensor_id: Frame(r.sensor_id, k, t_ns, r.image) for r in renders})
            ctx = FrameContext(fs, rig)
            for st in stages:
                st.process(fs, ctx)
            found += ctx.selected_sensor is not None and ctx.gaze is not None and ctx.gaze.source == "face"
    finally:
        for st in stages:
            st.close()
        world.close()
    assert found == 3
