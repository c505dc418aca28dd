"""Detection / tracking camera selection (seed 002 Section II-D)."""

from __future__ import annotations

import numpy as np
import pytest

from gazetable.core.rig import default_rig
from gazetable.core.types import FaceObservation, FrameSet, ViewQuality
from gazetable.service.perception.selector import CameraSelector, SelectorStage, view_cost_deg
from gazetable.service.stage import CameraRun, FrameContext

CAMS = ("face_right", "face_centre", "face_left")


def obs(sid: str, frontal: float, *, view: ViewQuality = ViewQuality(), quality: float = 1.0) -> FaceObservation:
    return FaceObservation(sensor_id=sid, t_ns=0, bbox_px=(0, 0, 100, 100), landmarks_px=np.zeros((478, 2)),
                           head_R_cam=np.eye(3), head_t_cam_mm=np.array([0, 0, 600.0]), quality=quality,
                           eye_corners_px=np.zeros((2, 2, 2)), frontalness_deg=frontal, view=view)


def step(sel: CameraSelector, views: dict[str, float], *, available: tuple[str, ...] = CAMS,
         t_ns: int | None = None) -> tuple[list[str], str | None, str]:
    """One FrameSet the way the face stage drives the selector: first run, fallback, update
    (``available``: the cameras with a frame in it; ``t_ns``: its time, for the selector's hold)."""
    plan = sel.cameras_to_run(list(available), t_ns=t_ns)
    ran = list(plan.run)
    faces = {s: obs(s, views[s]) for s in ran if s in views}
    # The head pose predicts the other views exactly here (the face stage uses the rig).
    more = sel.extra_cameras(faces, views, list(available), holding=plan.holding)
    extra = [s for s in more.inline if s not in ran]
    ran += extra
    faces.update({s: obs(s, views[s]) for s in extra if s in views})
    chosen, reason = sel.update(faces, ran=ran, holding=plan.holding, check=more.reason)
    return ran, chosen, reason


def test_detection_picks_the_most_frontal_view_then_tracks_one_camera():
    sel = CameraSelector(CAMS, check_period=5)
    ran, chosen, reason = step(sel, {"face_right": 40, "face_centre": 3, "face_left": 38})
    assert ran == list(CAMS) and chosen == "face_centre" and reason.startswith("detection")
    ran, chosen, reason = step(sel, {"face_right": 40, "face_centre": 4, "face_left": 38})
    assert ran == ["face_centre"] and chosen == "face_centre" and reason == "tracking on face_centre"


def test_periodic_check_runs_all_every_period_and_switches_only_when_clearly_better():
    sel = CameraSelector(CAMS, check_period=4, switch_margin_deg=5.0)
    step(sel, {"face_right": 30, "face_centre": 10, "face_left": 50})
    runs = [len(step(sel, {"face_right": 12, "face_centre": 14, "face_left": 50})[0]) for _ in range(8)]
    # 12 vs 14 deg is within the margin: the checks (every 4th FrameSet) run no other camera.
    assert runs == [1] * 8 and sel.chosen == "face_centre"
    runs = []
    for _ in range(4):
        ran, chosen, reason = step(sel, {"face_right": 2, "face_centre": 14, "face_left": 50})
        runs.append(ran)
    assert chosen == "face_right" and "clearly better" in reason
    assert ["face_centre", "face_right"] in runs and all(len(r) <= 2 for r in runs)  # only the better one ran


def test_lost_face_or_pose_past_limit_runs_the_others_in_the_same_frameset():
    sel = CameraSelector(CAMS, frontal_limit_deg={"face_centre": 20.0})
    step(sel, {"face_right": 40, "face_centre": 3, "face_left": 38})
    ran, chosen, reason = step(sel, {"face_right": 15, "face_left": 60})  # centre lost the face
    assert ran == ["face_centre", "face_right", "face_left"] and chosen == "face_right"
    assert "lost face on face_centre" in reason
    for _ in range(3):
        ran, chosen, _ = step(sel, {"face_right": 24, "face_centre": 30, "face_left": 50})
        assert chosen == "face_right"  # 24 < default limit 25: stays tracking on one camera
        assert ran == ["face_right"]
    ran, chosen, reason = step(sel, {"face_right": 35, "face_centre": 6, "face_left": 50})
    assert ran == ["face_right", "face_centre"] and chosen == "face_centre" and "limit" in reason
    # Past every camera's limit: no other view is better, so it stays (and says it is tracking).
    _, chosen, reason = step(sel, {"face_right": 70, "face_centre": 40, "face_left": 80})
    assert chosen == "face_centre" and reason == "tracking on face_centre"


def test_no_face_anywhere_returns_to_detection_and_says_so():
    sel = CameraSelector(CAMS)
    step(sel, {"face_centre": 3})
    ran, chosen, reason = step(sel, {})
    assert chosen is None and "no face in any camera" in reason and "face_centre" in reason
    assert sel.phase == "detection"
    assert step(sel, {})[0] == list(CAMS)


def test_costs_penalise_missing_eye_small_face_and_bad_config():
    assert view_cost_deg(obs("a", 10, view=ViewQuality(eye_missing=(True, False)))) > view_cost_deg(obs("a", 30))
    assert view_cost_deg(obs("a", 5, view=ViewQuality(too_small=True))) > view_cost_deg(obs("a", 30))
    with pytest.raises(ValueError, match="unknown sensors"):
        CameraSelector(CAMS, frontal_limit_deg={"face_top": 10.0})
    with pytest.raises(ValueError, match="no face cameras"):
        CameraSelector(())


def test_selector_stage_fills_the_context():
    rig = default_rig()
    sel = CameraSelector(CAMS)
    ctx = FrameContext(FrameSet(0, 0, {}), rig)
    ctx.faces = {"face_left": obs("face_left", 8.0)}
    ctx.camera_run = CameraRun(ran=CAMS)
    SelectorStage(sel).process(ctx.frameset, ctx)
    assert ctx.selected_sensor == "face_left" and "detection" in ctx.selection_reason
    assert ctx.selector_phase == "tracking"


def test_a_past_the_limit_check_that_found_nothing_better_is_not_repeated_every_frameset():
    sel = CameraSelector(CAMS, check_period=10, default_limit_deg=25.0)
    sel.update({s: obs(s, f) for s, f in zip(CAMS, (50, 10, 40))}, ran=CAMS)  # detection: face_centre
    predicted = {"face_right": 60.0, "face_left": 20.0}  # the pose says face_left would be better...

    reasons: list[str] = []

    def frameset(frontal: float, left_seen: float | None) -> list[str]:
        faces = {"face_centre": obs("face_centre", frontal)}
        more = sel.extra_cameras(faces, predicted, list(CAMS))
        extra = more.inline
        if "face_left" in extra and left_seen is not None:
            faces["face_left"] = obs("face_left", left_seen)
        sel.update(faces, ran=["face_centre", *extra], check=more.reason)
        reasons.append(more.reason)
        return extra

    assert frameset(30.0, 35.0) == ["face_left"] and reasons[-1] == "past"  # ...but it is not
    assert sel.chosen == "face_centre"
    assert [frameset(31.0, 35.0) for _ in range(3)] == [[], [], []]  # same turn: not re-run
    assert frameset(35.5, 36.0) == ["face_left"]  # turned further by the margin: checked again
    for _ in range(9):  # check_period 10: the 10th FrameSet after a check is due
        assert frameset(35.5, 36.0) == []
    assert frameset(35.5, 36.0) == ["face_left"] and reasons[-1] == "periodic"  # the cadence still runs
    frameset(10.0, None)  # back inside the limit: the next turn past it checks at once
    assert frameset(30.0, 20.0) == ["face_left"] and sel.chosen == "face_left"
