"""The bus with real Zenoh sessions: a listener in another process, queryables, liveliness,
client mode through a router, and a flood of malformed inputs."""

from __future__ import annotations

import json
import random
import time

import jsonschema
import numpy as np
import pytest
import zenoh

from gazetable.core.rig import default_rig
from gazetable.core.types import (AttentionEstimate, Cue, Episode, Frame, FrameSet, GazeRay,
                                  Marker, SensorHealth, TableObject)
from gazetable.service.bus import BusConfig, BusStage, TableBus, client_config
from gazetable.service.bus.schemas import load_schema
from gazetable.service.pipeline_spec import start_workers
from gazetable.service.stage import FrameContext
from tests.integration.bus_helpers import free_port, read_lines, start_listener

STEM_BY_KEY = {"gaze": "gaze", "attention": "attention", "episodes": "episode",
               "objects": "objects", "health": "health"}


def _ctx(i: int, t_ns: int) -> tuple[FrameSet, FrameContext]:
    img = np.zeros((4, 4, 3), np.uint8)
    fs = FrameSet(i, t_ns, {"face_centre": Frame("face_centre", i, t_ns, img)})
    ctx = FrameContext(frameset=fs, rig=default_rig(), session_id=7, child_code="C01")
    ctx.gaze = GazeRay(t_ns, (0.0, 0.0, 300.0), (1.0, 0.0, 0.0), 0.9, "face_centre")
    ctx.attention = AttentionEstimate(t_ns, {"cup": 0.7, "elsewhere": 0.3}, "cup", 0.7,
                                      "face_centre", 0.9)
    ctx.objects = [TableObject("cup", "cup", (100.0, 0.0, 40.0), (60.0, 60.0, 80.0),
                               (0.1, -0.2), 80.0, t_ns)]
    ctx.selected_sensor, ctx.selection_reason = "face_centre", "most frontal"
    ctx.health = {"face_centre": SensorHealth("face_centre", "ok", 30.0, 0, 0, 0.01, t_ns=t_ns)}
    if i == 3:
        ctx.episodes = [Episode("fixation", "cup", t_ns - 10**9, t_ns, 1.0, 0.8)]
    return fs, ctx


# attention is published with CongestionControl.DROP (a stale estimate must never block the stage):
# Zenoh drops it when a link's queue is not drained within 1 ms, which a starved two-core VM missed
# once in a fresh-clone run (2 of 3 arrived). Tests that count messages exactly are about routing,
# not that policy: their buses (and router) wait up to 100 ms before dropping.
_DROP_WAIT = ("transport/link/tx/queue/congestion_control/drop/wait_before_drop", "100000")


@pytest.fixture()
def bus_port() -> int:
    return free_port()


def test_listener_in_other_process_gets_valid_messages(bus_port: int) -> None:
    cues: list[Cue] = []
    # the exact counts below: DROP-mode gaze/attention wait 100 ms, not 1 ms, on a starved VM (see _DROP_WAIT)
    with TableBus(BusConfig(table_id="t1", listen=(f"tcp/127.0.0.1:{bus_port}",), extra_json5=dict([_DROP_WAIT])),
                  on_cue=cues.append) as bus:
        stage = BusStage(bus)
        (sender,) = start_workers(stage.workers())  # as the daemon starts it
        # 5 gaze + 5 attention + 1 episode + 1 objects + 1 health (both change-only) = 13
        proc = start_listener("gazetable/t1/**", f"tcp/127.0.0.1:{bus_port}", count=13)
        assert bus.wait_for_subscribers("attention", timeout_s=10)
        t0 = time.monotonic_ns()
        for i in range(5):
            stage.process(*_ctx(i, t0 + i * 33_000_000))
        lines = read_lines(proc)
        stage.close()
        sender.join(5.0)
    kinds: dict[str, int] = {}
    for line in lines:
        key = line["key"].split("/")[2]
        kinds[key] = kinds.get(key, 0) + 1
        jsonschema.validate(line["payload"], load_schema(STEM_BY_KEY[key]))
    assert kinds == {"gaze": 5, "attention": 5, "episodes": 1, "objects": 1, "health": 1}
    assert [ln["key"] for ln in lines if "health" in ln["key"]] == ["gazetable/t1/health/face_centre"]
    att = [ln["payload"] for ln in lines if ln["key"].endswith("attention")]
    assert AttentionEstimate.from_dict(att[-1]).map_target == "cup"


def test_queryables_answer_and_inputs_reach_callback(bus_port: int) -> None:
    cues: list[Cue] = []
    markers: list[Marker] = []
    ep = f"tcp/127.0.0.1:{bus_port}"
    with TableBus(BusConfig(table_id="t2", listen=(ep,)), on_cue=cues.append,
                  on_marker=markers.append) as bus:
        stage = BusStage(bus)
        stage.process(*_ctx(0, time.monotonic_ns()))  # the queryables' state (the messages are not looked at here)
        stage.close()
        with zenoh.open(client_config([ep], mode="peer")) as other:
            state = [json.loads(r.ok.payload.to_bytes()) for r in
                     other.get("gazetable/t2/state", timeout=5.0) if r.ok is not None]
            sess = [json.loads(r.ok.payload.to_bytes()) for r in
                    other.get("gazetable/t2/session", timeout=5.0) if r.ok is not None]
            assert len(state) == 1 and len(sess) == 1
            jsonschema.validate(state[0], load_schema("state"))
            jsonschema.validate(sess[0], load_schema("session"))
            assert state[0]["tracking_sensor"] == "face_centre"
            assert [o["object_id"] for o in state[0]["objects"]] == ["cup"]
            assert sess[0]["session_id"] == 7 and sess[0]["child_code"] == "C01"
            cue = Cue(time.monotonic_ns(), "robot", "cup", "c1")
            other.put("gazetable/t2/cue", json.dumps(cue.to_dict()))
            other.put("gazetable/t2/marker",
                      json.dumps(Marker(time.monotonic_ns(), "trial_start", "bus").to_dict()))
            deadline = time.monotonic() + 5
            while (not cues or not markers) and time.monotonic() < deadline:
                time.sleep(0.02)
    assert cues == [cue]
    assert markers[0].kind == "trial_start"


def test_liveliness_token_disappears_when_bus_closes(bus_port: int) -> None:
    ep = f"tcp/127.0.0.1:{bus_port}"
    watcher_port = free_port()
    events: list[tuple[str, str]] = []
    # The watcher listens and the bus connects to it, so the watcher outlives the bus.
    with zenoh.open(_peer_listening(watcher_port)) as watcher:
        sub = watcher.liveliness().declare_subscriber(
            "gazetable/*/alive", lambda s: events.append((str(s.key_expr), str(s.kind))),
            history=True)
        bus = TableBus(BusConfig(table_id="t3", listen=(ep,),
                                 connect=(f"tcp/127.0.0.1:{watcher_port}",))).open()
        _wait(lambda: any("PUT" in k for _, k in events))
        alive = [r for r in watcher.liveliness().get("gazetable/t3/alive", timeout=3.0)
                 if r.ok is not None]
        assert len(alive) == 1
        bus.close()
        _wait(lambda: any("DELETE" in k for _, k in events))
        sub.undeclare()
    assert events[0] == ("gazetable/t3/alive", "SampleKind.PUT")
    assert events[-1] == ("gazetable/t3/alive", "SampleKind.DELETE")


def test_client_mode_through_router(bus_port: int) -> None:
    router_ep = f"tcp/127.0.0.1:{bus_port}"
    conf = zenoh.Config()
    conf.insert_json5("mode", '"router"')
    conf.insert_json5("listen/endpoints", json.dumps([router_ep]))
    conf.insert_json5("scouting/multicast/enabled", "false")
    conf.insert_json5(*_DROP_WAIT)
    with zenoh.open(conf):
        with TableBus(BusConfig(table_id="t4", mode="client", connect=(router_ep,),
                                extra_json5=dict([_DROP_WAIT]))) as bus:
            proc = start_listener("gazetable/t4/attention", router_ep, count=3, mode="client")
            assert bus.wait_for_subscribers("attention", timeout_s=10)
            for i in range(3):
                bus.publish_attention(AttentionEstimate(i, {"robot": 1.0}, "robot", 1.0))
            lines = read_lines(proc)
    assert [ln["payload"]["t_ns"] for ln in lines] == [0, 1, 2]


def test_ten_thousand_malformed_inputs_are_counted(bus_port: int) -> None:
    ep = f"tcp/127.0.0.1:{bus_port}"
    good: list[object] = []
    rng = random.Random(6)
    valid_cue = Cue(1, "therapist", "cup").to_dict()

    def junk() -> bytes:
        r = rng.random()
        if r < 0.25:
            return bytes(rng.randrange(256) for _ in range(rng.randrange(1, 40)))
        if r < 0.5:
            d = dict(valid_cue)
            d[rng.choice(list(d))] = rng.choice([None, -1, "x", [], {}, 1.5, True])
            try:  # a mutation that happens to stay valid gets an unknown field
                Cue.from_dict(d)
                d["bogus"] = 1
            except ValueError:
                pass
            return json.dumps(d).encode()
        if r < 0.75:
            return json.dumps(rng.choice([[], 3, "cue", None, {"schema": "gazetable.cue/2"}])).encode()
        return b"{" * rng.randrange(1, 30)

    with TableBus(BusConfig(table_id="t5", listen=(ep,)), on_cue=good.append,
                  on_marker=good.append) as bus:
        with zenoh.open(client_config([ep], mode="peer")) as other:
            pc = other.declare_publisher("gazetable/t5/cue",
                                         congestion_control=zenoh.CongestionControl.BLOCK)
            pm = other.declare_publisher("gazetable/t5/marker",
                                         congestion_control=zenoh.CongestionControl.BLOCK)
            _wait(lambda: pc.matching_status.matching and pm.matching_status.matching)
            for i in range(10_000):
                (pc if i % 2 else pm).put(junk())
            pc.put(json.dumps(valid_cue))
            _wait(lambda: bus.stats()["cue"]["ok"] + bus.stats()["cue"]["malformed"]
                  + bus.stats()["marker"]["malformed"] >= 10_001, timeout_s=30)
        st = bus.stats()
    assert st["cue"]["malformed"] + st["marker"]["malformed"] == 10_000
    assert good == [Cue.from_dict(valid_cue)]


def _peer_listening(port: int) -> zenoh.Config:
    conf = client_config([], mode="peer")
    conf.insert_json5("listen/endpoints", json.dumps([f"tcp/127.0.0.1:{port}"]))
    return conf


def _wait(cond, *, timeout_s: float = 10.0) -> None:  # type: ignore[no-untyped-def]
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if cond():
            return
        time.sleep(0.02)
    raise AssertionError("condition not met in time")
