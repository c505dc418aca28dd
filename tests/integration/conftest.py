"""Integration fixtures: a five-sensor session recorded once per test run with SessionWriter."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from gazetable.core.rig import default_rig
from gazetable.core.types import Frame
from gazetable.drivers.base import StreamInfo
from gazetable.drivers.session_format import SessionWriter

SESSION_FPS = 30.0
SESSION_SECONDS = 2.0


def _image(w: int, h: int, i: int, shade: int) -> np.ndarray:
    """A gradient with a bright square that moves with the frame index (cheap to encode)."""
    img = np.empty((h, w, 3), np.uint8)
    img[...] = (np.arange(w, dtype=np.uint16) * 255 // w).astype(np.uint8)[None, :, None]
    img[..., 1] = shade
    x = (i * 13) % (w - 60)
    y = (i * 7) % (h - 60)
    img[y:y + 60, x:x + 60] = 255
    return img


@pytest.fixture(scope="session")
def five_sensor_session(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """2 s at 30 fps of all five default-rig sensors (three 1280x720 colour, two 640x400 colour+depth)."""
    rig = default_rig()
    streams = [StreamInfo(sid, s.role, s.camera.width, s.camera.height, SESSION_FPS, has_depth=s.has_depth)
               for sid, s in rig.sensors.items()]
    path = tmp_path_factory.mktemp("replay") / "five"
    period_ns = int(1e9 / SESSION_FPS)
    t0 = 1_000_000_000
    with SessionWriter(path, rig=rig, streams=streams, meta={"made_by": "tests/integration/conftest.py"}) as w:
        for i in range(int(SESSION_SECONDS * SESSION_FPS)):
            for k, st in enumerate(streams):
                depth = None
                if st.has_depth:
                    depth = np.full((st.height, st.width), 800 + 10 * i, np.uint16)
                # Sensors a few ms apart, as real unsynchronised cameras are.
                w.write(Frame(st.sensor_id, i, t0 + i * period_ns + k * 2_000_000,
                              _image(st.width, st.height, i, 40 * k), depth))
    return path
