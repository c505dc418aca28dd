"""Sync flash: synthetic cameras with known lags and frame rates; offsets are recovered."""

from __future__ import annotations

import numpy as np
import pytest

from gazetable.core.types import Frame, Marker
from gazetable.drivers.eventbox_sync import (FlashDetector, apply_offsets, flash_duration_ns,
                                             latency_offsets)

LAGS_MS = {"face_left": 20.0, "face_centre": 45.0, "oak_child": 80.0}
PERIOD_MS = {"face_left": 1000 / 30, "face_centre": 1000 / 25, "oak_child": 1000 / 30}


def _scene(rng: np.random.Generator, n_flashes: int = 20, dur_ms: int = 120):
    flashes = [Marker(int((1000 + 1000 * i + rng.uniform(0, 300)) * 1e6), "sync_flash",
                      "event_box", f"dur_ms={dur_ms}") for i in range(n_flashes)]
    on = np.array([m.t_ns for m in flashes]) / 1e6
    yy, xx = np.mgrid[0:90, 0:120]
    led = (yy - 30) ** 2 + (xx - 80) ** 2 <= 16
    frames = []
    for sid, lag in LAGS_MS.items():
        p = PERIOD_MS[sid]
        expo_ms = np.arange(rng.uniform(0, p), on[-1] + 1000, p)
        for k, e in enumerate(expo_ms):
            img = rng.integers(40, 70, (90, 120, 3), dtype=np.uint8)
            if np.any((e >= on) & (e < on + dur_ms)):
                img[led] = 255
            frames.append(Frame(sid, k, int((e + lag) * 1e6), img))
    frames.sort(key=lambda f: f.t_ns)
    return flashes, frames


def test_recovers_known_per_camera_offsets() -> None:
    flashes, frames = _scene(np.random.default_rng(3))
    det = FlashDetector(downscale=2)
    for f in frames:
        det.push(f)
    off = latency_offsets(flashes, det)
    assert set(off) == set(LAGS_MS)
    for sid, lag in LAGS_MS.items():
        assert off[sid].flashes_used == 20
        assert abs(off[sid].offset_ns / 1e6 - lag) < 7.0, (sid, off[sid])
    fixed = apply_offsets({"face_left": 10**9, "unknown": 5}, off)
    assert fixed["unknown"] == 5 and fixed["face_left"] == 10**9 - off["face_left"].offset_ns


def test_camera_that_never_sees_the_led_is_absent_and_errors_are_named() -> None:
    rng = np.random.default_rng(4)
    flashes, _ = _scene(rng, n_flashes=2)
    det = FlashDetector()
    for k in range(30):
        det.push(Frame("face_right", k, k * 33_000_000,
                       rng.integers(40, 70, (90, 120, 3), dtype=np.uint8)))
    assert latency_offsets(flashes, det) == {}
    with pytest.raises(ValueError, match="no sync_flash"):
        latency_offsets([Marker(1, "reward", "api")], det)
    with pytest.raises(ValueError, match="face_right"):
        det.push(Frame("face_right", 99, 0, np.zeros((4, 4), np.uint8)))
    with pytest.raises(KeyError, match="oak_table"):
        det.intervals("oak_table")
    with pytest.raises(ValueError, match="dur_ms"):
        flash_duration_ns(Marker(1, "sync_flash", "api", "no duration"))
