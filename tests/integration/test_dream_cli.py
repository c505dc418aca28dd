"""`gazetable import-dream` and `gazetable export` end to end, including export from the store."""

from __future__ import annotations

import csv
import json
from pathlib import Path

import pytest
from typer.testing import CliRunner

from gazetable.cli.main import app
from gazetable.core.types import AttentionEstimate, GazeRay
from gazetable.drivers.dream import validate
from gazetable.service.store import open_store

from tests.paths import DREAM_DIR as DREAM  # noqa: E402
pytestmark = pytest.mark.skipif(not (DREAM / "data_example.json").is_file(),
                                reason=f"DREAM sample not at {DREAM}")
runner = CliRunner()


def test_import_then_export_dream_and_csv(tmp_path: Path) -> None:
    r = runner.invoke(app, ["import-dream", str(DREAM / "data_example.json"), "--out",
                            str(tmp_path / "s"), "--schema", str(DREAM / "dream.1.1.json")])
    assert r.exit_code == 0, r.output
    assert "1780 frames" in r.output
    r = runner.invoke(app, ["export", str(tmp_path / "s"), "--format", "dream", "--out",
                            str(tmp_path / "o.json"), "--schema", str(DREAM / "dream.1.1.json")])
    assert r.exit_code == 0, r.output
    assert validate(json.loads((tmp_path / "o.json").read_text()), DREAM / "dream.1.1.json") == []
    r = runner.invoke(app, ["import-dream", str(tmp_path / "o.json"), "--out", str(tmp_path / "t")])
    assert r.exit_code == 0, r.output  # our own export imports again


def test_export_from_store_and_bad_sessions(tmp_path: Path) -> None:
    data = tmp_path / "data"
    cfg = tmp_path / "gazetable.toml"
    cfg.write_text(f'data_dir = "{data}"\n')
    with open_store(data) as store:
        sid = store.start_session(table_id="t1", child_code="K7", start_ns=0)
        for i in range(40):
            t = i * 33_333_333
            g = GazeRay(t, (-650.0, 0.0, 300.0), (1.0, 0.0, -0.1), 0.9, "face_centre")
            store.add_gaze(sid, g)
            store.add_attention(sid, AttentionEstimate(t, {"robot": 0.9, "elsewhere": 0.1},
                                                       "robot", 0.9))
        store.end_session(sid)
        store.flush()
    r = runner.invoke(app, ["export", str(sid), "--format", "csv", "--config", str(cfg),
                            "--out", str(tmp_path / "s.csv")])
    assert r.exit_code == 0, r.output
    rows = list(csv.DictReader((tmp_path / "s.csv").open()))
    assert len(rows) == 40 and {row["map_target"] for row in rows} == {"robot"}
    r = runner.invoke(app, ["export", str(sid), "--format", "dream", "--config", str(cfg),
                            "--out", str(tmp_path / "s.json"),
                            "--schema", str(DREAM / "dream.1.1.json")])
    assert r.exit_code == 0, r.output
    doc = json.loads((tmp_path / "s.json").read_text())
    assert len(doc["eye_gaze"]["rx"]) == 40
    r = runner.invoke(app, ["export", "4242", "--format", "csv", "--config", str(cfg)])
    assert r.exit_code == 2 and "session 4242 does not exist" in r.output
    (tmp_path / "junk.json").write_text("[1, 2]")
    r = runner.invoke(app, ["import-dream", str(tmp_path / "junk.json"), "--out",
                            str(tmp_path / "j")])
    assert r.exit_code == 2 and "junk.json: not DREAM" in r.output
