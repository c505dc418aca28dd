"""A stage that raises on every frame, through the running service: the attention stage with no
targets to attend to. The pipeline counts it, the other stages go on, the robot receives an
attention message saying so on the bus (not silence), and the state queryable, the dashboard and
the API's health show the failing stage.

Real parts: the daemon on synthetic FaultDevices, a Zenoh session listened to from another
process, the viser dashboard and uvicorn behind the login.
"""

from __future__ import annotations

import json
import re
import time
import types

import httpx
import jsonschema
import pytest
import zenoh

from gazetable.cli.web_cmd import start_web
from gazetable.core.rig import default_rig
from gazetable.core.types import AttentionEstimate, FrameSet, GazeRay
from gazetable.drivers.base import StreamInfo
from gazetable.drivers.fault import FaultDevice
from gazetable.service.attention import AttentionStage
from gazetable.service.bus import BusConfig, BusStage, TableBus, client_config
from gazetable.service.bus.schemas import load_schema
from gazetable.service.config import Config
from gazetable.service.daemon import Daemon
from gazetable.service.pipeline_spec import ANALYSIS, PipelineSpec, StageSpec, bus_stage
from gazetable.service.stage import FrameContext
from gazetable.web.dashboard import Dashboard, DashboardStage
from tests.integration.bus_helpers import free_port, read_lines, start_listener


class Gaze:
    name = "gaze"

    def process(self, frameset: FrameSet, ctx: FrameContext) -> None:
        ctx.gaze = GazeRay(frameset.t_ref_ns, (-650.0, 0.0, 300.0), (1.0, 0.0, 0.0), 0.8, "face_centre")

    def close(self) -> None:
        pass


class NoTargets:
    """The table's objects stage found nothing, and this rig has no fixed targets either."""

    name = "objects"

    def process(self, frameset: FrameSet, ctx: FrameContext) -> None:
        ctx.objects = []

    def close(self) -> None:
        pass


@pytest.fixture(scope="module")
def run(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("faults")
    ep = f"tcp/127.0.0.1:{free_port()}"
    rig = default_rig()
    dash = Dashboard(rig, port=18690)
    out = types.SimpleNamespace()
    with TableBus(BusConfig(table_id="tf", listen=(ep,))) as bus:
        spec = PipelineSpec((StageSpec(Gaze(), ANALYSIS, writes=("gaze",)),
                             StageSpec(NoTargets(), ANALYSIS, writes=("objects",)),
                             StageSpec(AttentionStage(), ANALYSIS, reads=("gaze", "objects"),
                                       writes=("attention", "attention_map")),
                             bus_stage(BusStage(bus)),
                             StageSpec(DashboardStage(dash), ANALYSIS, may_read=("gaze", "objects", "attention"))))
        devices = [FaultDevice(streams=[StreamInfo("face_centre", "face_cam", 64, 48, 30.0)], realtime=True,
                               device_id="synthetic:face_centre")]
        daemon = Daemon(Config(data_dir=tmp / "d"), devices=devices, spec=spec, store=None, rig=rig,
                        sensor_ids=["face_centre"])
        listener = start_listener("gazetable/tf/attention", ep, count=5)
        cfg = types.SimpleNamespace(data_dir=tmp / "web", web=types.SimpleNamespace(host="127.0.0.1", port=0))
        (tmp / "web").mkdir()
        lines: list[str] = []
        url, stop_web = start_web(cfg, None, dash, rig, announce=lines.append)
        try:
            daemon.start()
            out.received = read_lines(listener)
            with zenoh.open(client_config([ep], mode="peer")) as other:
                out.state = [json.loads(r.ok.payload.to_bytes()) for r in other.get("gazetable/tf/state", timeout=5.0)
                             if r.ok is not None]
            with httpx.Client(base_url=url, timeout=10.0) as c:
                out.health = c.get("/health").json()
                password = re.search(r"one-time password (\S+)", lines[0]).group(1)
                assert c.post("/login", json={"username": "therapist", "password": password}).status_code == 200
                out.api_state = c.get("/state").json()
            deadline = time.monotonic() + 5
            while "attention" not in dash._health_md.content and time.monotonic() < deadline:
                time.sleep(0.05)  # the dashboard redraws at most 15 times a second
            out.dashboard_md = dash._health_md.content
        finally:
            daemon.stop()
            stop_web()
        out.status = daemon.status()
    return out


def test_the_robot_receives_attention_failed_not_silence(run):
    assert len(run.received) == 5
    for line in run.received:
        jsonschema.validate(line["payload"], load_schema("attention"))
        est = AttentionEstimate.from_dict(line["payload"])
        assert est.map_target == "elsewhere" and est.posterior == {"elsewhere": 1.0} and est.gaze_confidence == 0.0
        assert est.error.startswith("attention failed: ValueError: no targets")


def test_the_failing_stage_is_counted_and_the_others_go_on(run):
    st = run.status["stages"]
    assert st["attention"]["errors"] == st["attention"]["calls"] >= 5
    assert all(st[k]["errors"] == 0 and st[k]["calls"] == st["attention"]["calls"] for k in ("gaze", "bus", "dashboard"))
    assert run.status["stage_faults"]["attention"]["errors"] >= 5


def test_state_dashboard_and_health_show_the_failing_stage(run):
    (state,) = run.state
    jsonschema.validate(state, load_schema("state"))
    assert state["stages"]["attention"]["recent"] and "no targets" in state["stages"]["attention"]["last_error"]
    assert "| attention |" in run.dashboard_md and "(now)" in run.dashboard_md
    assert run.health["status"] == "degraded" and run.health["stages"]["attention"] >= 1
    assert "no targets" in run.api_state["stage_faults"]["attention"]["last_error"]
