"""Episodes, joint attention, captions and the event inbox (issue 5 items 5-6)."""

from __future__ import annotations

import json
import threading

import pytest

from gazetable.core.types import ELSEWHERE, AttentionEstimate, Cue, Marker, TableObject
from gazetable.service.attention.episodes import CaptionTemplates, EpisodeTracker
from gazetable.service.attention.events import EventInbox

MS = 1_000_000
BALL = TableObject("obj1", "red ball", (-200.0, 250.0, 30.0), (60.0, 60.0, 60.0), (-0.1, 0.3), 100.0, 0)
OBJS = {"obj1": BALL}


def _est(t_ms: int, target: str, p: float = 0.9) -> AttentionEstimate:
    post = {target: p, ELSEWHERE: 1 - p} if target != ELSEWHERE else {ELSEWHERE: p}
    return AttentionEstimate(t_ms * MS, post, target, p)


def _run(tr: EpisodeTracker, seq: list[tuple[int, int, str]], *, step_ms: int = 33) -> list:
    out = []
    for start, end, tgt in seq:
        for t in range(start, end, step_ms):
            out += tr.update(_est(t, tgt), t * MS, OBJS)
    return out


def test_fixation_needs_min_dwell_and_flicker_does_not_split_it():
    tr = EpisodeTracker()
    eps = _run(tr, [(0, 500, ELSEWHERE), (500, 1000, "obj1"), (1000, 1100, "robot"), (1100, 1600, "obj1"),
                    (1600, 2400, ELSEWHERE)])
    eps += tr.flush(2400 * MS, OBJS)
    fix = [e for e in eps if e.kind == "fixation"]
    assert len(fix) == 1 and fix[0].target == "obj1"  # the 100 ms glance at the robot is hysteresis
    assert fix[0].duration_s == pytest.approx(1.1, abs=0.05)
    assert fix[0].caption == "the red ball on your left"
    assert not [e for e in eps if e.kind == "eye_contact"]


def test_eye_contact_and_look_away():
    tr = EpisodeTracker()
    eps = _run(tr, [(0, 600, "robot"), (600, 1500, ELSEWHERE), (1500, 1900, "therapist")])
    eps += tr.flush(1900 * MS, OBJS)
    kinds = [(e.kind, e.target) for e in eps]
    assert kinds == [("eye_contact", "robot"), ("look_away", ELSEWHERE), ("eye_contact", "therapist")]


def test_joint_attention_success_latency_and_failure():
    confirmed: list[str] = []
    tr = EpisodeTracker(confirm=confirmed.append)
    tr.on_cue(Cue(1000 * MS, "robot", "obj1", "c1"))
    tr.on_cue(Cue(1000 * MS, "therapist", "obj9", "c2"))
    eps = _run(tr, [(0, 1800, ELSEWHERE), (1800, 2600, "obj1"), (2600, 7000, ELSEWHERE)])
    ja = {e.cue_id: e for e in eps if e.kind == "joint_attention"}
    assert ja["c1"].success is True and ja["c1"].latency_s == pytest.approx(0.8, abs=0.05)
    assert ja["c2"].success is False and ja["c2"].latency_s is None
    assert confirmed == ["obj1"]  # only the success teaches the prior


def test_reward_marker_confirms_the_current_fixation_only():
    confirmed: list[str] = []
    tr = EpisodeTracker(confirm=confirmed.append)
    _run(tr, [(0, 600, "obj1")])
    tr.on_marker(Marker(600 * MS, "reward", "api"))
    tr.on_marker(Marker(600 * MS, "prompt", "api"))
    assert confirmed == ["obj1"]
    _run(tr, [(600, 4000, ELSEWHERE)])
    tr.on_marker(Marker(4000 * MS, "reward", "api"))  # long after: nothing to confirm
    assert confirmed == ["obj1"]


def test_captions_are_replaceable(tmp_path):
    fr = dict(CaptionTemplates().table, object="le {label} {where}", left="à ta gauche")
    p = tmp_path / "fr.json"
    p.write_text(json.dumps(fr), encoding="utf-8")
    t = CaptionTemplates.from_json(p)
    assert t.caption("obj1", OBJS) == "le red ball à ta gauche"
    with pytest.raises(ValueError, match="unknown placeholder"):
        CaptionTemplates(dict(fr, robot="{colour} robot"))
    with pytest.raises(ValueError, match="lack"):
        CaptionTemplates({"object": "x"}, source="bad.json")


def test_inbox_is_thread_safe_bounded_and_typed():
    box = EventInbox(maxlen=1000)
    def put(k: int) -> None:
        for i in range(200):
            box.put_cue(Cue(i, "robot", f"o{k}"))
            box.put_marker(Marker(i, "reward", "bus"))
    th = [threading.Thread(target=put, args=(k,)) for k in range(4)]
    [t.start() for t in th]
    [t.join() for t in th]
    cues, markers = box.drain()
    assert len(cues) == 800 and len(markers) == 800 and box.drain() == ([], [])
    small = EventInbox(maxlen=2)
    for i in range(5):
        small.put_cue(Cue(i, "robot", "x"))
    assert [c.t_ns for c in small.drain()[0]] == [3, 4] and small.dropped == 3
    with pytest.raises(TypeError, match="Cue"):
        box.put_cue("obj1")  # type: ignore[arg-type]


def test_frames_without_gaze_neither_extend_nor_break_a_short_gap():
    tr = EpisodeTracker()
    eps = _run(tr, [(0, 400, "obj1")])
    for t in range(400, 700, 33):  # 0.3 s without a face: bridged
        eps += tr.update(_est(t, ELSEWHERE), t * MS, OBJS, valid=False)
    eps += _run(tr, [(700, 900, "obj1")])
    for t in range(900, 1600, 33):  # 0.7 s: the fixation ends where the data ended
        eps += tr.update(_est(t, ELSEWHERE), t * MS, OBJS, valid=False)
    fix = [e for e in eps if e.kind == "fixation"]
    assert len(fix) == 1 and fix[0].end_ns == 898 * MS  # last frame at 700 + 6 x 33 ms and not [e for e in eps if e.kind == "look_away"]
