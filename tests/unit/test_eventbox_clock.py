"""The event box's clock fit (drivers/eventbox_clock.py) on simulated exchanges: a box that
stamps a command when it reads it and answers 1-3 ms later, seconds off and drifting."""

from __future__ import annotations

import numpy as np
import pytest

from gazetable.drivers.eventbox_clock import BoxClockError, PingSample, fit_box_clock


def _exchanges(rng: np.random.Generator, *, n: int, offset_s: float, drift_ppm: float,
               heartbeat_crossing: bool = False) -> tuple[list[PingSample], callable]:
    epoch = 10**12

    def box_ns(host_ns: float) -> float:
        return (host_ns - epoch) * (1 + drift_ppm * 1e-6) + offset_s * 1e9

    out = []
    for k in range(n):
        sent = epoch + k * 0.15e9 + rng.uniform(0, 0.05e9)
        read = sent + rng.uniform(0.05e6, 1e6)  # the box reads the command (and stamps it)
        out.append(PingSample(int(sent), int(read + rng.uniform(1e6, 3e6)), int(box_ns(read) // 1e6)))
    if heartbeat_crossing:  # a heartbeat stamped 2 ms before a ping arrives as its answer
        sent = epoch + 3.3e9
        out.append(PingSample(int(sent), int(sent + 0.5e6), int(box_ns(sent - 2e6) // 1e6)))
    return out, box_ns


@pytest.mark.parametrize("seed", range(5))
def test_maps_box_stamps_to_host_time_within_a_millisecond_and_a_quarter(seed: int) -> None:
    rng = np.random.default_rng(seed)
    offset_s, drift = rng.uniform(3, 9), rng.uniform(-200, 200)
    samples, box_ns = _exchanges(rng, n=100, offset_s=offset_s, drift_ppm=drift, heartbeat_crossing=seed % 2 == 1)
    fit = fit_box_clock(samples)
    assert fit.drift_ppm == pytest.approx(-drift, abs=60)  # host per box tick: the box's drift, negated
    for host in np.linspace(10**12, 10**12 + 15e9, 7):  # an LED onset anywhere in the measurement
        err_ms = (fit.host_ns(int(box_ns(host) // 1e6)) - host) / 1e6
        assert abs(err_ms) < 1.25, (seed, err_ms)  # the counter's own millisecond included
    assert 0 < fit.rtt_p50_ns < 6e6 and 0 < fit.jitter_ns < 1e6


def test_too_few_or_impossible_replies_are_refused() -> None:
    with pytest.raises(BoxClockError, match="2 ping replies, need at least 5"):
        fit_box_clock([PingSample(0, 1, 0)] * 2)
    with pytest.raises(BoxClockError, match="arrived before its ping"):
        fit_box_clock([PingSample(10, 5, k) for k in range(6)])
    with pytest.raises(BoxClockError, match="runs .* off the host's"):
        fit_box_clock([PingSample(k * 10**9, k * 10**9 + 10**6, k * 500) for k in range(8)])
