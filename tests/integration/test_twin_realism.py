"""Realism: MediaPipe's face landmarker finds the twin's face (>= 98 % at |yaw| <= 30 deg)."""

from __future__ import annotations

import numpy as np
import pytest

from gazetable.core.models import ModelError, require_model
from gazetable.core.rig import default_rig
from gazetable.drivers.twin.realism import FaceProbe, truth_yaw_pitch_deg
from gazetable.drivers.twin.scenario import parse_scenario
from gazetable.drivers.twin.world import TwinWorld

RIG = default_rig()
YAWS = (-60, -45, -30, -15, 0, 15, 30, 45, 60)


def _sweep_text() -> str:
    parts = ['name = "probe"\nduration_s = 20.0\n\n[blinks]\nrate_per_min = 0.0\n']
    for k, yaw in enumerate(YAWS):
        eye_yaw = (-8, 0, 8)[k % 3]
        parts.append(f'[[script]]\nlook_at = "ahead"\nhead_yaw_deg = {yaw}\nhead_pitch_deg = {(-5, 0, 5)[k % 3]}\n'
                     f'eye_yaw_deg = {eye_yaw}\nhold_s = 1.0\n')
    return "\n".join(parts)


@pytest.fixture(scope="module")
def probe() -> FaceProbe:
    try:
        require_model()
    except ModelError as exc:
        pytest.skip(f"face landmarker model not installed: {exc}")
    p = FaceProbe()
    yield p
    p.close()


def test_landmarker_detects_twin_faces(probe: FaceProbe) -> None:
    sc = parse_scenario(_sweep_text(), rig=RIG, source="probe.toml")
    hits = total = 0
    yaw_err = []
    for seed in (0, 1, 2):
        w = TwinWorld(sc, rig=RIG, seed=seed, sensor_ids=["face_right", "face_centre", "face_left"], with_ids=False)
        try:
            for k in range(len(YAWS)):
                for r in w.render(k + 0.6):  # after the head has settled
                    yaw, _ = truth_yaw_pitch_deg(np.array(r.truth["head"]["R"]), RIG.sensor(r.sensor_id).T_table_sensor)
                    if abs(yaw) > 30.0:
                        continue
                    total += 1
                    res = probe.detect(r.image)
                    if res is not None:
                        hits += 1
                        yaw_err.append(res.yaw_deg - yaw)
        finally:
            w.close()
    assert total >= 30
    assert hits / total >= 0.98, f"detected {hits}/{total}"
    # the landmarker's yaw follows the truth (sign and rough size), not a fixed pose
    assert float(np.median(np.abs(yaw_err))) < 6.0
