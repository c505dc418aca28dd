"""``gazetable twin``: scenarios list, render to a session, bad scenario errors with line/field."""

from __future__ import annotations

import json
from pathlib import Path

from typer.testing import CliRunner

from gazetable.cli.main import app


def test_twin_scenarios_and_render(tmp_path: Path) -> None:
    runner = CliRunner()
    res = runner.invoke(app, ["twin", "scenarios"])
    assert res.exit_code == 0
    for name in ("gaze_eval", "yaw_sweep", "demo", "cue_reactive"):
        assert name in res.output
    out = tmp_path / "sess"
    res = runner.invoke(app, ["twin", "render", "cue_reactive", "--out", str(out), "--seconds", "0.4", "--fps", "5",
                              "--seed", "2"])
    assert res.exit_code == 0, res.output
    manifest = json.loads((out / "manifest.json").read_text())
    assert manifest["has_truth"] and manifest["meta"]["scenario"] == "cue_reactive" and manifest["meta"]["seed"] == 2
    assert len(list((out / "face_left.ids").glob("*.png"))) == 2
    assert len((out / "oak_child.jsonl").read_text().splitlines()) == 2
    # a second render into the same folder refuses instead of mixing sessions
    res = runner.invoke(app, ["twin", "render", "cue_reactive", "--out", str(out), "--seconds", "0.2"])
    assert res.exit_code == 2 and "not empty" in res.output


def test_twin_render_bad_scenario(tmp_path: Path) -> None:
    bad = tmp_path / "bad.toml"
    bad.write_text('name = "b"\nduration_s = 3\n\n[[script]]\nlook_at = "unicorn"\nhold_s = 1\n')
    res = CliRunner().invoke(app, ["twin", "render", str(bad), "--out", str(tmp_path / "o")])
    assert res.exit_code == 2
    assert "bad.toml:5: field 'script[0].look_at'" in res.output and "unicorn" in res.output
    assert not (tmp_path / "o").exists()
