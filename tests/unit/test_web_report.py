"""Session summaries and the HTML report, from rows in a real Store."""

from __future__ import annotations

import re

import numpy as np
import pytest

from gazetable.core.types import AttentionEstimate, Cue, Episode, GazeRay, Marker, TableObject
from gazetable.service.store import open_store
from gazetable.web.report import render_report
from gazetable.web.sessiondata import SessionData
from gazetable.web.storeview import StoreView, StoreViewError

DT_NS = 33_333_333  # 30 Hz


@pytest.fixture
def filled(tmp_path):
    """One session: 90 frames (3 s): 1 s car, 1 s robot, 1 s elsewhere; 1/3 of frames untracked."""
    store = open_store(tmp_path)
    sid = store.start_session(child_code="R1", start_ns=0)
    t0 = 10_000_000_000
    for i in range(90):
        t = t0 + i * DT_NS
        target = ("car", "robot", "elsewhere")[i // 30]
        source = "none" if i % 3 == 2 else "face"
        sensor = "face_left" if i < 45 else "face_centre"
        store.add_gaze(sid, GazeRay(t, (-650.0, 0.0, 300.0), (0.9, 0.0, -0.43), 0.8, sensor, source))
        store.add_attention(sid, AttentionEstimate(t, {target: 0.8}, target, 0.8, "face_left", 0.9))
    store.add_episode(sid, Episode("eye_contact", "robot", t0 + 30 * DT_NS, t0 + 60 * DT_NS, 1.0, 0.8))
    store.add_episode(sid, Episode("eye_contact", "robot", t0 + 61 * DT_NS, t0 + 70 * DT_NS, 0.3, 0.7))
    store.add_cue(sid, Cue(t0, "robot", "car", "c1"))
    store.add_cue(sid, Cue(t0 + 50 * DT_NS, "therapist", "robot", "c2"))
    store.add_episode(sid, Episode("joint_attention", "car", t0, t0 + 20 * DT_NS, 0.6, 0.8, cue_id="c1",
                                   latency_s=0.45, success=True))
    store.add_marker(sid, Marker(t0 + 5 * DT_NS, "trial_start", "api"))
    store.upsert_object(sid, TableObject("car", "red car", (100.0, 0.0, 30.0), (60.0, 60.0, 60.0), (0.0, 0.0), 60.0, t0))
    store.add_label(sid, "car", "red car")
    store.flush()
    yield store, sid
    store.close()


def test_dwell_and_tracked_share(filled):
    store, sid = filled
    data = StoreView(store).report_data(sid)
    dwell = data.dwell_s()
    assert dwell["car"] == pytest.approx(1.0, abs=0.04)
    assert dwell["robot"] == pytest.approx(1.0, abs=0.04)
    assert dwell["elsewhere"] == pytest.approx(1.0, abs=0.04)
    share = data.tracked_share()
    assert share["none"] == pytest.approx(1 / 3, abs=1e-9)
    assert share["face_left"] + share["face_centre"] == pytest.approx(2 / 3, abs=1e-9)
    assert share["face_left"] == pytest.approx(30 / 90, abs=1e-9)
    assert data.duration_s() == pytest.approx(89 * DT_NS / 1e9)
    assert data.label("car") == "red car"


def test_gaps_are_not_dwell():
    t = np.array([0, 33, 66, 5000, 5033], dtype=np.int64) * 1_000_000  # a 4.9 s hole
    d = SessionData(session={"session_id": 1}, att_t_ns=t, att_target=np.array(["a", "a", "a", "a", "b"], object),
                    att_probability=np.ones(5))
    dwell = d.dwell_s()
    assert dwell["a"] == pytest.approx(0.066 + 0.033, abs=1e-6) and dwell["a"] < 0.2


def test_report_has_every_section_with_numbers(filled):
    store, sid = filled
    html = render_report(StoreView(store).report_data(sid))
    for heading in ("Gaze target timeline", "Dwell per object", "Eye contact", "Joint attention", "Data quality"):
        assert f"<h2>{heading}</h2>" in html
    assert html.count("<svg") == 4  # timeline, dwell, latency, quality
    assert "<b>2</b> episodes, <b>1.3 s</b>" in html
    assert "<b>1/2</b> cues followed" in html and "median latency <b>0.45 s</b>" in html
    assert re.search(r"Face tracked in <b>66\.7%</b> of 90 frames", html)
    assert "red car" in html and "<script" not in html


def test_export_csv_rows_match_samples(filled):
    store, sid = filled
    rows = StoreView(store).report_data(sid).to_csv().splitlines()
    assert len(rows) == 91
    assert rows[0].split(",")[-3:] == ["map_target", "map_label", "map_probability"]
    assert rows[1].split(",")[-3:-1] == ["car", "red car"] and rows[-1].split(",")[-3] == "elsewhere"


def test_empty_session_report_says_so(tmp_path):
    with open_store(tmp_path) as store:
        sid = store.start_session(child_code="E1")
        html = render_report(StoreView(store).report_data(sid))
    assert "No attention decisions on a usable gaze stored" in html and "No gaze samples stored" in html
    assert "No data was stored in this session." in html


def test_unknown_session_named(tmp_path):
    with open_store(tmp_path) as store:
        with pytest.raises(StoreViewError, match="no session 42"):
            StoreView(store).report_data(42)


def test_frames_without_a_usable_gaze_are_missing_data_not_elsewhere(tmp_path):
    with open_store(tmp_path) as store:
        sid = store.start_session(child_code="G1")
        for i in range(60):  # 1 s on the robot, then 1 s without a gaze (the face lost)
            t = 10_000_000_000 + i * DT_NS
            seen = i < 30
            store.add_attention(sid, AttentionEstimate(t, {"robot" if seen else "elsewhere": 1.0},
                                                       "robot" if seen else "elsewhere", 1.0, "face_left",
                                                       0.9 if seen else 0.0))
        store.flush()
        data = StoreView(store).report_data(sid)
    assert set(data.dwell_s()) == {"robot", "elsewhere"} and data.dwell_s()["elsewhere"] == 0.0
    assert data.dwell_s()["robot"] == pytest.approx(1.0, abs=0.04)
