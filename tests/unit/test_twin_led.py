"""The twin's LED on command and its per-seed sensor latencies (scenario ``[led]``)."""

from __future__ import annotations

import pytest

from gazetable.core.rig import default_rig
from gazetable.drivers.twin.scenario import ScenarioError, load_scenario, parse_scenario
from gazetable.drivers.twin.world import DRAWN_LATENCY_MS, sensor_latencies_ns

BASE = 'name = "x"\nduration_s = 5.0\n[[script]]\nlook_at = "robot"\nhold_s = 5.0\n'


def test_drawn_latencies_are_per_seed_within_the_ranges() -> None:
    rig = default_rig()
    sc = load_scenario("led_sync", rig=rig)
    assert sc.led_latency_drawn and sc.led_period_s == 0.0
    draws = [sensor_latencies_ns(sc, rig, list(rig.sensors), seed=s) for s in range(20)]
    assert draws[3] == sensor_latencies_ns(sc, rig, list(rig.sensors), seed=3)  # deterministic
    assert len({d["face_left"] for d in draws}) == 20  # differ per seed
    for d in draws:
        for sid, ns in d.items():
            lo, hi = DRAWN_LATENCY_MS[rig.sensor(sid).role]
            assert lo * 1e6 <= ns <= hi * 1e6, (sid, ns)
    # a subset of sensors draws the same values as the whole rig
    assert sensor_latencies_ns(sc, rig, ["oak_table"], seed=3) == {"oak_table": draws[3]["oak_table"]}
    fixed = parse_scenario(BASE + '[led]\nlatency_ms = { face_left = 25.0 }\n', rig=rig)
    assert sensor_latencies_ns(fixed, rig, ["face_left", "face_right"], seed=3) == {"face_left": 25_000_000,
                                                                                    "face_right": 45_000_000}


@pytest.mark.parametrize("led, message", [
    ('latency_ms = 40', r"led\.latency_ms.*expected a table of sensor = ms or \"drawn\""),
    ('latency_ms = "random"', r"led\.latency_ms.*expected a table"),
    ('period_s = -1.0', r"led\.period_s.*must be >= 0"),
])
def test_bad_led_tables_name_the_field(led: str, message: str) -> None:
    with pytest.raises(ScenarioError, match=message):
        parse_scenario(BASE + f"[led]\n{led}\n", rig=default_rig(), source="x.toml")
