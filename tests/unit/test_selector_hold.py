"""Tracking holds through a late frame of the tracked camera instead of running every camera."""

from __future__ import annotations

from gazetable.service.perception.selector import CameraSelector
from tests.unit.test_perception_selector import CAMS, step

PERIOD_NS = 33_333_333


def frameset(sel: CameraSelector, views: dict[str, float], available: tuple[str, ...],
             i: int) -> tuple[list[str], str | None, str]:
    """FrameSet ``i`` as the face stage drives the selector, with only ``available`` cameras' frames."""
    return step(sel, views, available=available, t_ns=i * PERIOD_NS)


def test_late_tracked_frame_holds_then_resumes_tracking_on_one_camera():
    sel = CameraSelector(CAMS, hold_s=0.1)
    views = {"face_right": 40.0, "face_centre": 3.0, "face_left": 38.0}
    frameset(sel, views, CAMS, 0)
    others = ("face_right", "face_left")
    for n, i in ((1, 1), (2, 3)):  # face_centre's frame missed FrameSets 1 and 3 (2 superseded)
        ran, chosen, reason = frameset(sel, views, others, i)
        assert ran == [] and chosen == "face_centre" and sel.phase == "tracking"
        assert reason == f"holding face_centre: no frame from it ({n} FrameSet(s))"
    ran, chosen, reason = frameset(sel, views, CAMS, 4)  # back: one camera again, the hold reset
    assert ran == ["face_centre"] and chosen == "face_centre" and sel.held == 0 and reason == "tracking on face_centre"
    assert frameset(sel, views, others, 5)[0] == []  # a new gap holds anew


def test_a_gap_longer_than_the_hold_runs_the_others_and_switches():
    sel = CameraSelector(CAMS, hold_s=0.05)
    views = {"face_right": 20.0, "face_centre": 3.0, "face_left": 38.0}
    frameset(sel, views, CAMS, 0)
    others = ("face_right", "face_left")
    assert [frameset(sel, views, others, i)[0] for i in (1, 2)] == [[], []]  # 0 and 33 ms into the gap
    ran, chosen, reason = frameset(sel, views, others, 3)  # 67 ms: the camera is gone, not late
    assert ran == ["face_right", "face_left"] and chosen == "face_right" and "switched to face_right" in reason
    assert frameset(sel, views, others, 4)[0] == ["face_right"]  # and tracks there


def test_no_hold_without_a_tracked_camera_or_a_time():
    sel = CameraSelector(CAMS, hold_s=1.0)
    ran, chosen, _ = frameset(sel, {"face_left": 10.0}, ("face_right", "face_left"), 0)
    assert ran == ["face_right", "face_left"] and chosen == "face_left"
    assert sel.cameras_to_run(["face_right"]).run == ["face_right"]  # no FrameSet time given: no hold
