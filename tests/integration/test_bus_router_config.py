"""deploy/zenoh-router.json5 as a real router (a Python session in router mode runs the same
zenoh core as zenohd): tables in client mode reach each other's keys, other key spaces do not."""

from __future__ import annotations

import json
import time
from pathlib import Path

import zenoh

from gazetable.core.types import AttentionEstimate
from gazetable.service.bus import BusConfig, TableBus, client_config
from tests.integration.bus_helpers import free_port

ROUTER_CONF = Path(__file__).resolve().parents[2] / "deploy" / "zenoh-router.json5"


def test_router_config_links_tables_and_filters_keys() -> None:
    port = free_port()
    ep = f"tcp/127.0.0.1:{port}"
    conf = zenoh.Config.from_file(str(ROUTER_CONF))
    conf.insert_json5("listen/endpoints", json.dumps([ep]))
    got: list[str] = []
    with zenoh.open(conf):
        with TableBus(BusConfig(table_id="tA", mode="client", connect=(ep,))) as bus, \
                zenoh.open(client_config([ep])) as robot:
            robot.declare_subscriber("gazetable/*/attention", lambda s: got.append(str(s.key_expr)))
            robot.declare_subscriber("other/**", lambda s: got.append(str(s.key_expr)))
            assert bus.wait_for_subscribers("attention", timeout_s=10)
            bus.publish_attention(AttentionEstimate(1, {"robot": 1.0}, "robot", 1.0))
            other = bus.session.declare_publisher("other/thing")
            deadline = time.monotonic() + 2  # the router drops the other/** subscription,
            while not other.matching_status.matching and time.monotonic() < deadline:
                time.sleep(0.02)  # so this never matches with the ACL in place
            other.put(b"x")
            deadline = time.monotonic() + 3
            while not got and time.monotonic() < deadline:
                time.sleep(0.02)
            time.sleep(0.3)  # give a wrongly routed "other/thing" time to arrive
            state = [r for r in robot.get("gazetable/tA/state", timeout=5.0) if r.ok is not None]
    assert got == ["gazetable/tA/attention"]
    assert len(state) == 1
