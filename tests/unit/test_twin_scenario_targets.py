"""The twin's scenario features for scoring targets: child proportions and faces, the robot's
moving head, the therapist's own seat, near-miss looks, per-cue responses."""

from __future__ import annotations

import numpy as np
import pytest

from gazetable.core.geometry import angle_between_deg
from gazetable.core.rig import default_rig
from gazetable.drivers.twin.eyes import EyeLooks
from gazetable.drivers.twin.head import HELD_OUT_IDENTITY, HeadAssetError, build_head, photo_rgb
from gazetable.drivers.twin.scenario import ScenarioError, load_scenario, parse_scenario
from gazetable.drivers.twin.timeline import Timeline

RIG = default_rig()
BASE = """name = "t"
duration_s = 10.0

[[objects]]
id = "cube"
shape = "box"
size_mm = [50, 50, 50]
position_mm = [0, 0]
"""


def _timeline(text: str, seed: int = 0) -> Timeline:
    sc = parse_scenario(text, rig=RIG, source="t.toml")
    head = build_head(sc.ipd_mm, identity=sc.identity, lower_face_scale=sc.lower_face_scale,
                      eyeball_radius_mm=sc.eyeball_radius_mm)
    return Timeline(sc, rig=RIG, head=head, looks=EyeLooks.from_seed(seed), seed=seed)


def test_shipped_target_scenarios_use_child_proportions() -> None:
    for name in ("session_mix", "eye_contact", "joint_attention", "gaze_calib"):
        sc = load_scenario(name, rig=RIG)
        assert sc.ipd_mm < 55.0 and sc.lower_face_scale < 1.0 and sc.eyeball_radius_mm < 12.0
    assert load_scenario("gaze_eval", rig=RIG).lower_face_scale == 1.0  # the old figures' child is unchanged


def test_child_face_is_shorter_below_the_eyes_and_has_smaller_eyes() -> None:
    adult = build_head(52.0)
    child = build_head(52.0, lower_face_scale=0.8, eyeball_radius_mm=11.0)
    assert np.min(child.face_vertices_mm[:, 2]) > 0.85 * np.min(adult.face_vertices_mm[:, 2])
    # the eyes sit 1-1.5 mm nearer the cornea's landmark: a smaller ball behind the same iris
    assert 0.5 < child.eyeball_centres_mm["left"][0] - adult.eyeball_centres_mm["left"][0] < 2.0
    assert np.allclose(child.face_vertices_mm[:, 2][adult.face_vertices_mm[:, 2] > 0],
                       adult.face_vertices_mm[:, 2][adult.face_vertices_mm[:, 2] > 0])


def test_held_out_face_is_a_different_photo_and_an_unknown_one_is_refused() -> None:
    a, b = photo_rgb(), photo_rgb(HELD_OUT_IDENTITY)
    assert a.shape == (512, 512, 3) and b.shape == (600, 512, 3)
    ha, hb = build_head(52.0), build_head(52.0, identity=HELD_OUT_IDENTITY)
    assert hb.identity == HELD_OUT_IDENTITY and not np.allclose(ha.face_vertices_mm, hb.face_vertices_mm)
    assert np.linalg.norm(hb.face_vertices_mm[473] - hb.face_vertices_mm[468]) == pytest.approx(52.0)
    with pytest.raises(HeadAssetError, match="unknown face identity"):
        build_head(52.0, identity="nobody")


@pytest.mark.parametrize("bad,field", [
    ("[child]\nface = \"nobody\"\n", "child.face"),
    ("[child]\nlower_face_scale = 0.3\n", "child.lower_face_scale"),
    ("[child]\neyeball_radius_mm = 20\n", "child.eyeball_radius_mm"),
    ("[therapist]\noffset_mm = [0, 900, 0]\n", "therapist.offset_mm"),
    ("[[script]]\nlook_at = \"ahead\"\noffset_deg = [5, 0]\nhold_s = 1\n", "script[0].offset_deg"),
    ("[[script]]\nlook_at = \"cube\"\nhold_s = 1\n[[events]]\nt_s = 1\nkind = \"robot\"\noffset_mm = [0, 500, 0]\n",
     "events[0].offset_mm"),
    ("[[script]]\nlook_at = \"cube\"\nhold_s = 1\n[[events]]\nt_s = 1\nkind = \"cue\"\ntarget = \"cube\"\ndelay_s = 20\n",
     "events[0].delay_s"),
])
def test_bad_new_fields_name_the_field(bad: str, field: str) -> None:
    text = BASE + bad + ("" if "[[script]]" in bad else '[[script]]\nlook_at = "cube"\nhold_s = 1.0\n')
    with pytest.raises(ScenarioError, match=field.replace("[", r"\[").replace("]", r"\]")):
        parse_scenario(text, rig=RIG, source="t.toml")


def test_robot_head_turns_and_moves_and_the_child_follows_it() -> None:
    tl = _timeline(BASE + '[[script]]\nlook_at = "robot"\nhold_s = 10.0\n'
                   '[[events]]\nt_s = 2.0\nkind = "robot"\nyaw_deg = 30.0\noffset_mm = [-100, 80, -40]\n')
    rest, moved = tl.at(1.0), tl.at(4.0)
    assert np.allclose(rest.robot_head.t, RIG.targets["robot"].position_mm)
    assert np.allclose(rest.robot_head.R[:, 0], [-1, 0, 0])  # facing the child
    assert np.allclose(moved.robot_head.t, np.asarray(RIG.targets["robot"].position_mm) + [-100, 80, -40])
    assert float(angle_between_deg(moved.robot_head.R[:, 0], [-1, 0, 0])) == pytest.approx(30.0, abs=1e-6)
    assert moved.robot_head.R[1, 0] < 0  # + yaw turns to the robot's left: the table's -y
    assert moved.looked_at == "robot"
    mid = 0.5 * (moved.eyeball_centres_mm["left"] + moved.eyeball_centres_mm["right"])
    assert float(angle_between_deg(moved.fixation_point_mm - mid, moved.robot_head.t - mid)) < 0.01


def test_near_miss_is_elsewhere_at_its_angle_and_the_therapist_sits_off_the_rig() -> None:
    tl = _timeline(BASE + '[therapist]\noffset_mm = [0, -40, 30]\n'
                   '[[script]]\nlook_at = "therapist"\nhold_s = 2.0\n'
                   '[[script]]\nlook_at = "robot"\noffset_deg = [10.0, 0.0]\nhold_s = 2.0\n'
                   '[[script]]\nlook_at = "robot"\noffset_deg = [2.0, 0.0]\nhold_s = 2.0\n')
    on, miss, inside = tl.at(1.5), tl.at(3.5), tl.at(5.5)
    assert np.allclose(on.state.therapist_mm, np.asarray(RIG.targets["therapist"].position_mm) + [0, -40, 30])
    assert on.looked_at == "therapist"
    assert miss.looked_at == "elsewhere"
    to_robot = RIG.targets["robot"].position_mm - tl.eye_mm
    assert float(angle_between_deg(miss.fixation_point_mm - tl.eye_mm, to_robot)) == pytest.approx(10.0, abs=0.05)
    assert miss.fixation_point_mm[1] > 0  # + is the child's left
    assert inside.looked_at == "robot"  # 2 deg from the centre is still on the 180 mm head


def test_cues_have_their_own_delay_and_may_be_ignored() -> None:
    tl = _timeline(BASE + '[[script]]\nlook_at = "robot"\nhold_s = 10.0\n'
                   '[[events]]\nt_s = 1.0\nkind = "cue"\ntarget = "cube"\ndelay_s = 2.0\n'
                   '[[events]]\nt_s = 6.0\nkind = "cue"\ntarget = "cube"\nreact = false\n')
    assert tl.at(2.5).looked_at == "robot" and tl.at(3.5).looked_at == "cube"
    assert all(tl.at(t).looked_at == "robot" for t in (6.5, 7.0, 8.0, 9.0))
