"""The real DREAM sample through the attention posterior and episodes (bench/dream_replay.py)."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[2]
from tests.paths import DREAM_DIR  # noqa: E402

DATA = DREAM_DIR / "data_example.json"


@pytest.mark.skipif(not DATA.exists(), reason="DREAM sample not present")
def test_dream_replay_reports_valid_gaze_decisions_and_eye_contact(tmp_path):
    out = subprocess.run([sys.executable, str(ROOT / "bench" / "dream_replay.py"), "--quick", "--data", str(DATA)],
                         capture_output=True, text=True, timeout=120, check=True)
    last = json.loads(out.stdout.strip().splitlines()[-1])
    assert set(last) == {"valid_gaze_share", "decided_share_non_elsewhere", "eye_contact_episodes", "eye_contact_s"}
    # 1780 frames, 722 without eye gaze and more without a head position
    assert 0.3 < last["valid_gaze_share"] < 0.6
    assert 0.0 < last["decided_share_non_elsewhere"] <= 1.0
    assert last["eye_contact_episodes"] >= 0 and last["eye_contact_s"] >= 0
    bad = tmp_path / "bad.json"
    bad.write_text(json.dumps({"frame_rate": 25, "skeleton": {"head": {"x": [1], "y": [2]}}, "eye_gaze": {}}))
    err = subprocess.run([sys.executable, str(ROOT / "bench" / "dream_replay.py"), "--data", str(bad)],
                         capture_output=True, text=True, timeout=120)
    assert err.returncode != 0 and "skeleton.head" in err.stderr
