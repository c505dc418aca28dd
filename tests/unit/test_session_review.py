"""After the session, on a real store: the attention indices, corrections (checked, ordered, a
confirmation for an object), notes, the summary written at the end (HTML, a two-page PDF, the
indices), the palette, and an episode stage that learns a therapist's confirmation."""

from __future__ import annotations

import re

import pytest

from gazetable.core.rig import default_rig
from gazetable.core.types import AttentionEstimate, Cue, Episode, FrameSet, GazeRay, TableObject
from gazetable.service.attention.prior import PRIOR_KEY, PriorBook
from gazetable.service.attention.stages import EpisodeStage
from gazetable.service.stage import FrameContext
from gazetable.service.store import open_store
from gazetable.web.corrections import CorrectionError, correct
from gazetable.web.indices import Indices, session_indices
from gazetable.web.palette import FIXED, OBJECT_COLOURS, natural_key, target_colours, text_colour
from gazetable.web.storeview import StoreView, StoreViewError
from gazetable.web.summary import SessionSummaries, write_summary

T0 = 10_000_000_000
CAR = TableObject("obj1", "red car", (0.0, 0.0, 30.0), (60.0, 60.0, 60.0), (-0.1, 0.3), 104.0, T0)
CUP = TableObject("obj2", "blue cup", (100.0, 0.0, 40.0), (70.0, 70.0, 80.0), (0.2, -0.1), 127.0, T0)


@pytest.fixture
def session(tmp_path):
    """60 s at 10 Hz: 20 s on the car, 10 s the robot, 30 s elsewhere; one eye contact, one cue followed."""
    with open_store(tmp_path) as store:
        sid = store.start_session(child_code="K1", start_ns=T0, rig={"name": "r1", "date": "2026-12-01",
                                                                      "sensors": {"face_left": {"role": "face_cam",
                                                                                                "rms_px": 0.31}}})
        for i in range(600):
            t = T0 + i * 100_000_000
            target = "obj1" if i < 200 else ("robot" if i < 300 else "elsewhere")
            store.add_gaze(sid, GazeRay(t, (-650.0, 0.0, 300.0), (1.0, 0.0, -0.3), 0.9, "face_left"))
            store.add_attention(sid, AttentionEstimate(t, {target: 0.9}, target, 0.9, "face_left", 0.9))
        store.upsert_object(sid, CAR)
        store.upsert_object(sid, CUP)
        store.add_episode(sid, Episode("fixation", "obj1", T0, T0 + 20 * 10**9, 20.0, 0.9, caption="the red car"))
        store.add_episode(sid, Episode("eye_contact", "robot", T0 + 20 * 10**9, T0 + 30 * 10**9, 10.0, 0.9))
        store.add_cue(sid, Cue(T0 + 5 * 10**8, "robot", "obj1", "c1"))
        store.add_episode(sid, Episode("joint_attention", "obj1", T0 + 5 * 10**8, T0 + 13 * 10**8, 0.8, 1.0,
                                       cue_id="c1", latency_s=0.8, success=True))
        store.end_session(sid, end_ns=T0 + 60 * 10**9)
        store.flush()
        yield store, sid


def test_indices_are_shares_rates_and_latency(session):
    store, sid = session
    ix = session_indices(StoreView(store).report_data(sid))
    assert ix.has_data and ix.duration_s == pytest.approx(59.9)
    assert ix.share == pytest.approx({"robot": 1 / 6, "therapist": 0.0, "objects": 1 / 3, "elsewhere": 0.5}, abs=0.01)
    assert ix.eye_contact_bouts == 1 and ix.eye_contact_mean_s == 10.0
    assert ix.eye_contact_per_min == pytest.approx(1 / (59.9 / 60))
    assert (ix.ja_cues, ix.ja_followed, ix.ja_success_rate, ix.ja_latency_s) == (1, 1, 1.0, 0.8)
    assert ix.looks == {"obj1": 1} and Indices.from_dict(ix.to_dict()) == ix


def test_corrections_are_checked_stored_in_order_and_confirm_objects(session):
    store, sid = session
    view = StoreView(store)
    row, confirm = correct(view, sid, user="ana", kind="was", target="obj2", t_s=5.0)
    assert row["system_target"] == "obj1" and row["t_s"] == pytest.approx(5.0)
    assert confirm is not None and confirm.object_id == "obj2" and confirm.child_code == "K1"
    assert confirm.mean_uv == CUP.mean_uv and confirm.others == [(CAR.mean_uv, CAR.size_mm)]
    row2, confirm2 = correct(view, sid, user="ben", kind="wrong", t_s=25.0)
    assert confirm2 is None and row2["system_target"] == "robot" and row2["target"] is None
    assert [(c["user"], c["kind"]) for c in store.corrections(sid)] == [("ana", "was"), ("ben", "wrong")]
    for kw, words in [({"kind": "was", "target": "obj1", "t_s": 999.0}, "outside session"),
                      ({"kind": "was", "t_s": 1.0}, "needs the target"),
                      ({"kind": "was", "target": "obj9", "t_s": 1.0}, "'obj9' is not a target"),
                      ({"kind": "maybe", "t_s": 1.0}, "kind: 'maybe'"),
                      ({"kind": "wrong"}, "has ended; say when")]:
        with pytest.raises(CorrectionError, match=words):
            correct(view, sid, user="ana", **kw)
    with pytest.raises(CorrectionError, match="already said 'obj1'") as e:
        correct(view, sid, user="ana", kind="was", target="obj1", t_s=1.0)
    assert e.value.status == 409
    with pytest.raises(StoreViewError, match="no session 77"):
        correct(view, 77, user="ana", kind="wrong", t_s=1.0)
    assert len(store.corrections(sid)) == 2  # refused ones stored nothing


def test_summary_is_the_report_a_two_page_pdf_and_the_indices(session):
    store, sid = session
    view = StoreView(store)
    correct(view, sid, user="ana", kind="was", target="obj2", t_s=5.0)
    store.add_note(sid, user="ana", text="tired after the break")
    sizes = write_summary(view, sid)
    got = store.summary(sid)
    assert got is not None and sizes == {"html": len(got["html"].encode()), "pdf": len(got["pdf"])}
    html = got["html"]
    for words in ("Attention indices", "red car", "tired after the break", "Corrections", "was blue cup",
                  "Rig r1 of 2026-12-01", "face_left (face_cam): reprojection 0.31 px", "Finished."):
        assert words in html, words
    assert got["pdf"].startswith(b"%PDF") and len(re.findall(rb"/Type\s*/Page\b", got["pdf"])) == 2
    assert got["indices"]["corrections"] == 1 and store.summary_indices() == {sid: got["indices"]}
    erased = store.erase_child("K1", who="admin1")
    assert erased["summaries"] == 1 and erased["corrections"] == 1 and erased["notes"] == 1


def test_an_empty_session_still_gets_a_summary_saying_so(tmp_path):
    with open_store(tmp_path) as store:
        sid = store.start_session(child_code="K2")
        store.end_session(sid)
        write_summary(StoreView(store), sid)
        got = store.summary(sid)
    assert "No data was stored in this session." in got["html"] and got["pdf"].startswith(b"%PDF")
    assert got["indices"]["has_data"] is False and got["indices"]["share"] == {}


def test_palette_is_okabe_ito_fixed_for_faces_and_in_id_order_for_objects():
    colours = target_colours(["obj10", "obj2", "robot", "elsewhere", "therapist"])
    assert colours["robot"] == FIXED["robot"] and colours["therapist"] == FIXED["therapist"]
    assert (colours["obj2"], colours["obj10"]) == OBJECT_COLOURS[:2]  # obj2 appeared first
    assert sorted(["obj10", "obj2", "obj1"], key=natural_key) == ["obj1", "obj2", "obj10"]
    assert text_colour(FIXED["robot"]) == "#FFFFFF" and text_colour(OBJECT_COLOURS[3]) == "#000000"


def test_episode_stage_learns_a_confirmation_between_frames(tmp_path):
    with open_store(tmp_path) as store:
        stage = EpisodeStage(priors=PriorBook(store))
        stage.learn_confirmed("K3", CUP.mean_uv, CUP.size_mm, others=[(CAR.mean_uv, CAR.size_mm)])
        assert store.get_child_param("K3", PRIOR_KEY) is None  # not before the stage's own thread runs
        ctx = FrameContext(FrameSet(1, T0, {}), default_rig())
        stage.process(ctx.frameset, ctx)
        stored = store.get_child_param("K3", PRIOR_KEY)
    assert stored is not None and '"samples": [[' in stored


def test_sessions_that_ended_without_a_summary_get_one_at_the_next_start(session):
    store, sid = session
    running = store.start_session(child_code="K1")
    summaries = SessionSummaries(StoreView(store))
    assert summaries.catch_up() == [sid]  # the ended one, not the running one
    summaries.close()
    assert summaries.written == [sid] and store.summary(sid) is not None and store.summary(running) is None
