"""``gazetable calibrate`` end to end on twin-rendered images: resumable, and bad input is a message."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import cv2
import numpy as np
import pytest
from typer.testing import CliRunner

from gazetable.calibration.board import BoardSpec
from gazetable.cli import calibrate_cmd
from gazetable.cli.main import app
from gazetable.core.rig import default_rig, load_rig

runner = CliRunner()


@pytest.fixture(scope="module")
def twin_images(tmp_path_factory) -> Path:
    dst = tmp_path_factory.mktemp("twin") / "images"
    return calibrate_cmd.twin_capture(default_rig(), BoardSpec(), dst, seed=0, kinds=("table", "seat", "robot"))


def _ok(result) -> str:
    assert result.exit_code == 0, result.output
    assert "Traceback" not in result.output
    return result.output


def _refused(result, *words: str) -> str:
    out = " ".join(result.output.split())
    assert result.exit_code == 2, result.output
    assert "Traceback" not in result.output and "What to do" in out
    for w in words:
        assert w in out, (w, out)
    return out


def test_board_pdf(tmp_path) -> None:
    _ok(runner.invoke(app, ["calibrate", "board", "--out", str(tmp_path / "board.pdf")]))
    assert (tmp_path / "board.pdf").read_bytes()[:4] == b"%PDF"


def test_guided_run_resumes_and_writes_a_usable_rig(tmp_path, twin_images) -> None:
    work = tmp_path / "work"
    _ok(runner.invoke(app, ["calibrate", "intrinsics", "--work", str(work), "--from", str(twin_images)]))
    db = tmp_path / "data" / "gazetable.db"
    db.parent.mkdir()
    out = _ok(runner.invoke(app, ["calibrate", "run", "--work", str(work), "--from", str(twin_images),
                                  "--store", str(db)]))
    assert "intrinsics: done earlier" in out  # the half-finished run resumed
    from gazetable.service.store import Store
    store = Store(db, readonly=True)
    try:
        cals = store.calibrations()
    finally:
        store.close()
    assert len(cals) == 2 and "face_left" in json.dumps(cals[-1])  # after extrinsics and after targets
    assert "verification" in out and (work / "rig_top_view.png").exists() and (work / "report.json").exists()
    rig, truth = load_rig(work / "rig.toml"), default_rig()
    rig.require(sorted(truth.sensors))
    for sid, s in truth.sensors.items():
        assert np.linalg.norm(rig.sensors[sid].T_table_sensor.t - s.T_table_sensor.t) < 20.0, sid
        assert rig.sensors[sid].rms_px < 1.5 and rig.sensors[sid].date
    # The board held against the robot's face located the robot's head.
    assert "robot:" in out and "measured" in out
    assert np.linalg.norm(rig.targets["robot"].position_mm - truth.targets["robot"].position_mm) < 30.0
    out = _ok(runner.invoke(app, ["calibrate", "run", "--work", str(work), "--from", str(twin_images)]))
    assert "extrinsics: done earlier" in out and "targets: done earlier" in out


def test_no_board_and_too_few_views_are_messages(tmp_path, twin_images) -> None:
    empty = tmp_path / "empty"
    for sid in default_rig().sensors:
        (empty / sid).mkdir(parents=True)
    _refused(runner.invoke(app, ["calibrate", "intrinsics", "--work", str(tmp_path / "w1"), "--from", str(empty)]),
             "no board found")
    few = tmp_path / "few"
    for sid in default_rig().sensors:
        (few / sid).mkdir(parents=True)
        for f in sorted((twin_images / sid).glob("seat_0[0-2].png")):
            shutil.copy(f, few / sid / f.name)
    _refused(runner.invoke(app, ["calibrate", "intrinsics", "--work", str(tmp_path / "w2"), "--from", str(few)]),
             "usable view", "capture")


def test_unconnected_sensors_are_named(tmp_path, twin_images) -> None:
    work = tmp_path / "work"
    src = tmp_path / "no_anchor"
    shutil.copytree(twin_images, src)
    for f in src.glob("*/table*.png"):
        f.unlink()
    _ok(runner.invoke(app, ["calibrate", "intrinsics", "--work", str(work), "--from", str(src)]))
    _refused(runner.invoke(app, ["calibrate", "extrinsics", "--work", str(work), "--from", str(src)]),
             "not yet linked", "table centre")


def test_gaze_calibration_is_stored_and_compared(tmp_path) -> None:
    db = tmp_path / "data" / "gazetable.db"
    db.parent.mkdir()
    args = ["calibrate", "gaze", "--child", "C07", "--twin", "--from", str(tmp_path / "rec"), "--store", str(db)]
    out = _ok(runner.invoke(app, args))
    assert "residual" in out and "stored for child C07" in out
    out = _ok(runner.invoke(app, args + ["--seed", "1"]))
    assert "previous fit differs by" in out
    from gazetable.service.store import Store

    with Store(db, readonly=True) as store:  # each stored fit is in the audit log
        rows = store.audit_log(child_code="C07")
    assert [r["action"] for r in rows] == ["calibrated", "calibrated"] and rows[0]["who"].startswith("local:")
    assert "gaze model, residual" in rows[0]["detail"]
    _refused(runner.invoke(app, ["calibrate", "gaze", "--child", "C08", "--twin", "--twin-not-fixating",
                                 "--from", str(tmp_path / "rec2")]), "fixated only")


def test_live_capture_from_the_twin_device(tmp_path) -> None:
    # No --config: the composition root builds the twin device, so this is the live path
    # (open, read frames, detect, save, report links) on rendered frames with no board in them.
    out_dir = tmp_path / "captured"
    out = " ".join(_ok(runner.invoke(app, ["calibrate", "capture", "--views", "table", "--yes", "--settle-s", "0.5",
                                           "--out", str(out_dir)])).split())
    rig = default_rig()
    saved = {p.parent.name for p in out_dir.glob("*/table.png")}
    assert saved == set(rig.sensors), saved
    assert "no board" in out and "still unlinked" in out and "next: gazetable calibrate run --from" in out
    assert any(out_dir.glob("*/table.depth.png"))  # the depth units' depth is kept for the plane check
    # The depth units' colour is a still at 2x the stream (rendered through the scaled lens), their
    # depth stays at the stream size; the webcams keep their own size.
    for sid, s in rig.sensors.items():
        img = cv2.imread(str(out_dir / sid / "table.png"))
        scale = 2 if s.has_depth else 1
        assert img.shape[:2] == (scale * s.camera.height, scale * s.camera.width), (sid, img.shape)
        if s.has_depth:
            assert cv2.imread(str(out_dir / sid / "table.depth.png"), cv2.IMREAD_UNCHANGED).shape == \
                (s.camera.height, s.camera.width)


def test_from_dir_takes_stills_or_stream_size_and_refuses_another_aspect(tmp_path, twin_images) -> None:
    rig = default_rig()
    assert cv2.imread(str(twin_images / "oak_table" / "table.png")).shape[:2] == (800, 1280)  # stills
    src = tmp_path / "mixed"
    shutil.copytree(twin_images, src)
    for f in (src / "oak_child").glob("*.png"):  # oak_child at the stream's size, as a plain recording
        if not f.name.endswith(".depth.png"):
            cv2.imwrite(str(f), cv2.resize(cv2.imread(str(f)), (640, 400), interpolation=cv2.INTER_AREA))
    work = tmp_path / "work"
    _ok(runner.invoke(app, ["calibrate", "extrinsics", "--work", str(work), "--from", str(src)]))
    out = load_rig(work / "rig.toml")
    for sid in ("oak_child", "oak_table"):  # both stored at the stream's size, whatever the views' size
        assert (out.sensors[sid].camera.width, out.sensors[sid].camera.height) == (640, 400)
        assert np.linalg.norm(out.sensors[sid].T_table_sensor.t - rig.sensors[sid].T_table_sensor.t) < 20.0
    for f in (src / "oak_table").glob("*.png"):  # 4:3 is another crop of the sensor: refused, named
        if not f.name.endswith(".depth.png"):
            cv2.imwrite(str(f), cv2.resize(cv2.imread(str(f)), (1280, 960)))
    _refused(runner.invoke(app, ["calibrate", "extrinsics", "--work", str(tmp_path / "w2"), "--from", str(src)]),
             "oak_table", "aspect", "1280x960")
