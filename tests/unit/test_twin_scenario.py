"""Scenario parsing, errors naming line and field, and the timeline's eye/lid/head truth."""

from __future__ import annotations

import itertools

import numpy as np
import pytest

from gazetable.core.geometry import angle_between_deg, normalize
from gazetable.core.rig import default_rig
from gazetable.drivers.twin.eyes import EyeLooks, aim_eye, blink_closure
from gazetable.drivers.twin.head import build_head
from gazetable.drivers.twin.scenario import ScenarioError, load_scenario, parse_scenario, scenario_names
from gazetable.drivers.twin.timeline import Timeline

RIG = default_rig()

GOOD = """name = "t"
duration_s = 5.0

[[objects]]
id = "cube"
shape = "box"
size_mm = [50, 50, 50]
position_mm = [0, 0]

[[script]]
look_at = "cube"
hold_s = 1.0
"""


def test_shipped_scenarios_parse() -> None:
    names = scenario_names()
    for n in ("gaze_eval", "yaw_sweep", "demo", "cue_reactive"):
        assert n in names
        sc = load_scenario(n, rig=RIG)
        assert sc.name == n and sc.duration_s > 0


def test_gaze_eval_targets_spread() -> None:
    sc = load_scenario("gaze_eval", rig=RIG)
    objs = {o.object_id: o.position_mm + [0, 0, o.size_mm[2] / 2] for o in sc.objects}
    pts = []
    for f in sc.script:
        if f.look_at == "point":
            pts.append(f.point_mm)
        elif f.look_at in objs:
            pts.append(objs[f.look_at])
        else:
            pts.append(RIG.targets[f.look_at].position_mm)
    looks = {f.look_at for f in sc.script}
    assert {"robot", "therapist"} <= looks
    assert len(pts) >= 20
    d = np.array(pts) - RIG.child_eye_mm
    sep = min(float(angle_between_deg(d[i], d[j])) for i, j in itertools.combinations(range(len(d)), 2))
    assert sep >= 5.0


def test_yaw_sweep_steps() -> None:
    sc = load_scenario("yaw_sweep", rig=RIG)
    yaws = {abs(f.head_yaw_deg) for f in sc.script}
    assert {0.0, 15.0, 30.0, 45.0, 60.0} <= yaws


@pytest.mark.parametrize("bad,line,field", [
    (GOOD.replace('look_at = "cube"', 'look_at = "sphere9"'), 11, "script[0].look_at"),
    (GOOD.replace("position_mm = [0, 0]", "position_mm = [900, 0]"), 8, "objects[0].position_mm"),
    (GOOD.replace('shape = "box"', 'shape = "cone"'), 6, "objects[0].shape"),
    (GOOD.replace("hold_s = 1.0", "hold_s = -1"), 12, "script[0].hold_s"),
    (GOOD.replace("size_mm = [50, 50, 50]", "size_mm = [50, 50]"), 7, "objects[0].size_mm"),
    (GOOD.replace("duration_s = 5.0", "duration_s = 5.0\n[child]\nposition_mm = [0, 0, 300]"), 4, "child.position_mm"),
    (GOOD + "\n[[events]]\nt_s = 9.0\nkind = \"blink\"\n", 15, "events[0].t_s"),
])
def test_bad_scenario_names_line_and_field(bad: str, line: int, field: str) -> None:
    with pytest.raises(ScenarioError) as exc:
        parse_scenario(bad, rig=RIG, source="x.toml")
    msg = str(exc.value)
    assert f"x.toml:{line}:" in msg and field in msg


def test_malformed_and_unknown_event_object() -> None:
    with pytest.raises(ScenarioError, match=r"x.toml: malformed TOML.*line 2"):
        parse_scenario('name = "t"\nduration_s = = 3\n', rig=RIG, source="x.toml")
    bad = GOOD + '\n[[events]]\nt_s = 1.0\nkind = "move"\nobject = "ghost"\nto_mm = [0, 0]\n'
    with pytest.raises(ScenarioError, match=r"x.toml:17: field 'events\[0\].object'.*ghost"):
        parse_scenario(bad, rig=RIG, source="x.toml")
    with pytest.raises(ScenarioError, match="no scenario named"):
        load_scenario("nope", rig=RIG)


def test_kappa_and_aim() -> None:
    looks = EyeLooks.from_seed(3)
    for eye in ("left", "right"):
        k = looks.kappa_dir(eye)
        want = normalize(np.array([0.9, 0.3, -0.2]))
        R, vis = aim_eye(want, k)
        assert float(angle_between_deg(vis, want)) < 1e-6
        opt = R[:, 0]
        kappa = float(angle_between_deg(opt, vis))
        assert kappa == pytest.approx(float(np.hypot(looks.kappa_nasal_deg, looks.kappa_up_deg)), abs=0.1)
        # nasal: the visual axis lies toward the nose (-y for the left eye) of the optical axis
        assert np.sign((R.T @ vis)[1]) == (-1 if eye == "left" else 1)
    assert EyeLooks.from_seed(1).kappa_nasal_deg != EyeLooks.from_seed(2).kappa_nasal_deg


def test_timeline_truth_is_deterministic_and_consistent() -> None:
    sc = load_scenario("demo", rig=RIG)
    head = build_head(sc.ipd_mm)
    a = Timeline(sc, rig=RIG, head=head, looks=EyeLooks.from_seed(5), seed=5)
    b = Timeline(sc, rig=RIG, head=head, looks=EyeLooks.from_seed(5), seed=5)
    c = Timeline(sc, rig=RIG, head=head, looks=EyeLooks.from_seed(6), seed=6)
    assert np.array_equal(a.blinks, b.blinks) and not np.array_equal(a.blinks, c.blinks)
    m = a.at(1.5)  # holding on red_box
    assert m.looked_at == "red_box" and not m.in_saccade
    box = next(o for o in m.state.objects if o.object_id == "red_box").centre_mm()
    for e in ("left", "right"):
        to_box = box - m.eyeball_centres_mm[e]
        assert float(angle_between_deg(m.visual_axes[e], to_box)) < 0.01
        assert float(angle_between_deg(m.optical_axes[e], to_box)) > 2.0  # kappa
    assert a.at(45.0).present is False and a.at(45.0).state.T_table_head is None
    moved = {o.object_id: o.position_mm for o in a.at(25.0).state.objects}["blue_ball"]
    assert np.allclose(moved[:2], [120, -260])


def test_lids_follow_vertical_gaze_and_blink() -> None:
    sc = parse_scenario(GOOD.replace('look_at = "cube"\nhold_s = 1.0',
                                     'look_at = "ahead"\nhead_yaw_deg = 0.0\nhead_pitch_deg = 0.0\neye_pitch_deg = 20.0\nhold_s = 1.0\n'
                                     '\n[[script]]\nlook_at = "ahead"\nhead_yaw_deg = 0.0\nhead_pitch_deg = 0.0\neye_pitch_deg = -20.0\nhold_s = 1.0'),
                        rig=RIG)
    head = build_head(55.0)
    tl = Timeline(sc, rig=RIG, head=head, looks=EyeLooks.from_seed(0), seed=0)
    up, down = tl.at(0.8).state, tl.at(1.8).state
    assert up.lid_upper_mm["left"] > 2.0 and down.lid_upper_mm["left"] < -2.0
    assert blink_closure(1.09, np.array([1.0])) == 1.0 and blink_closure(0.5, np.array([1.0])) == 0.0
