"""DREAM import/export with the real sample and schemas from ../shared/datasets/dream/."""

from __future__ import annotations

import csv
import json
import math
from pathlib import Path

import numpy as np
import pytest

from gazetable.core.geometry import Pose
from gazetable.core.rig import default_rig
from gazetable.core.types import GazeRay
from gazetable.drivers.dream import DreamError, JOINTS, dream_transform, load_dream, validate
from gazetable.drivers.dream_session import (GazeSessionError, export_csv, export_dream,
                                             import_dream, load_gaze_session)

from tests.paths import DREAM_DIR as DREAM  # noqa: E402
SAMPLE, S10, S11 = DREAM / "data_example.json", DREAM / "dream.1.0.json", DREAM / "dream.1.1.json"
pytestmark = pytest.mark.skipif(not SAMPLE.is_file(), reason=f"DREAM sample not at {DREAM}")


def _nan(values: list) -> np.ndarray:
    return np.array([math.nan if v is None else v for v in values], float)


@pytest.fixture(scope="module")
def imported(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return import_dream(SAMPLE, tmp_path_factory.mktemp("dream") / "s", schema_path=S10)


def test_sample_date_fails_strict_but_import_is_lenient() -> None:
    doc = load_dream(SAMPLE)
    assert [e.split(":")[0] for e in validate(doc, S11)] == ["date"]
    assert validate(doc, S11, lenient_date=True) == []
    assert validate(doc, S10, lenient_date=True) == []


def test_import_replay_in_table_frame(imported: Path) -> None:
    s = load_gaze_session(imported)
    assert len(s.rays) == 1780 and s.frame_rate == pytest.approx(25.16)
    seen = [r for r in s.rays if r.source == "face"]
    assert 1000 < len(seen) < 1780
    d = np.array([r.direction for r in seen])
    assert np.allclose(np.linalg.norm(d, axis=1), 1.0)
    # The default transform puts the DREAM sensor at oak_child: heads land on the child's
    # side of the table (x < 0), above the table top.
    o = np.array([r.origin_mm for r in seen if "no head" not in r.reason])
    assert np.all(o[:, 0] < 0) and np.median(o[:, 2]) > 0
    rays = list(s.replay(start_ns=1_000))
    assert rays[0].t_ns == 1_000 and rays[-1].t_ns == pytest.approx(1_000 + 1779 / 25.16 * 1e9,
                                                                   abs=1e3)


def test_replay_runs_through_attention(imported: Path) -> None:
    from gazetable.service.attention.posterior import TargetSet, posterior
    rig = default_rig()
    ids = tuple(rig.targets)
    targets = TargetSet(ids, np.array([rig.targets[t].position_mm for t in ids], float),
                        np.array([float(np.max(rig.targets[t].size_mm)) / 2 for t in ids]),
                        np.ones(len(ids)), np.ones(len(ids)))
    ests = [posterior(r, targets) for r in load_gaze_session(imported).replay()]
    assert len(ests) == 1780
    assert all(abs(sum(e.posterior.values()) - 1.0) < 1e-6 for e in ests)
    assert {e.map_target for e in ests} >= {"elsewhere"}


def test_export_round_trip_keeps_lengths_and_validates(imported: Path, tmp_path: Path) -> None:
    s = load_gaze_session(imported)
    out = tmp_path / "back.json"
    for schema in (S11, S10):  # the sample has what 1.0 requires, so both must pass
        export_dream(s.rays, out, T_table_dream=s.T_table_source, skeleton_table=s.skeleton,
                     meta=s.meta, frame_rate=s.frame_rate, schema_path=schema,
                     version="1.0" if schema == S10 else "1.1")
    doc, orig = json.loads(out.read_text()), json.loads(SAMPLE.read_text())
    assert validate(doc, S11) == [] and validate(doc, S10) == []
    for key in ("eye_gaze", "head_gaze"):
        for c in ("rx", "ry", "rz"):
            a, b = _nan(orig[key][c]), _nan(doc[key][c])
            assert len(a) == len(b) == 1780
            assert np.array_equal(np.isnan(a), np.isnan(b))
            assert np.nanmax(np.abs(a - b)) < 0.02  # only our unit normalisation
    for j in JOINTS:
        for c in ("x", "y", "z", "confidence"):
            a, b = _nan(orig["skeleton"][j][c]), _nan(doc["skeleton"][j][c])
            assert np.array_equal(np.isnan(a), np.isnan(b))
            assert np.nanmax(np.abs(a - b)) < 1e-6
    assert doc["participant"] == orig["participant"] and doc["task"] == "TT"


def test_export_of_own_rays_and_csv(tmp_path: Path) -> None:
    rays = [GazeRay(i * 33_333_333, (-650.0, 0.0, 300.0), (1.0, 0.0, 0.0), 0.9, "face_centre")
            for i in range(30)]
    rays.append(GazeRay(30 * 33_333_333, (math.nan,) * 3, (math.nan,) * 3, 0.0, "", "none"))
    export_dream(rays, tmp_path / "own.json", schema_path=S11)
    doc = json.loads((tmp_path / "own.json").read_text())
    assert doc["frame_rate"] == pytest.approx(30.0, rel=1e-3)
    assert doc["eye_gaze"]["rx"][-1] is None and len(doc["skeleton"]["wrist_left"]["x"]) == 31
    with pytest.raises(DreamError, match="1.0"):
        export_dream(rays, tmp_path / "own10.json", version="1.0", schema_path=S10)
    export_csv(rays, tmp_path / "g.csv")
    rows = list(csv.DictReader((tmp_path / "g.csv").open()))
    assert len(rows) == 31 and rows[0]["dir_x"] == "1" and rows[-1]["dir_x"] == ""


def test_transform_axes_and_bad_inputs(tmp_path: Path) -> None:
    k, o = dream_transform(axes="kinect"), dream_transform()
    assert np.allclose(k.rotate(np.array([0, 0, 1.0])), o.rotate(np.array([0, 0, 1.0])))
    assert np.allclose(k.rotate(np.array([1.0, 0, 0])), -o.rotate(np.array([1.0, 0, 0])))
    notdream = tmp_path / "notes.json"
    notdream.write_text('{"hello": 1}')
    with pytest.raises(DreamError, match="notes.json: not DREAM"):
        import_dream(notdream, tmp_path / "x")
    (tmp_path / "t.txt").write_text("time,x\n")
    with pytest.raises(DreamError, match="t.txt: not DREAM"):
        import_dream(tmp_path / "t.txt", tmp_path / "x")
    doc = json.loads(SAMPLE.read_text())
    doc["eye_gaze"]["rx"] = doc["eye_gaze"]["rx"][:10]
    short = tmp_path / "short.json"
    short.write_text(json.dumps(doc))
    with pytest.raises(DreamError, match="differ in length"):
        import_dream(short, tmp_path / "y", T_table_dream=Pose.identity())
    doc["eye_gaze"]["rx"] = ["a"] * 1780
    short.write_text(json.dumps(doc))
    with pytest.raises(DreamError, match=r"short.json: not valid DREAM"):
        import_dream(short, tmp_path / "y", schema_path=S11)
    with pytest.raises(GazeSessionError, match="manifest.json"):
        load_gaze_session(tmp_path)
