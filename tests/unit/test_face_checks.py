"""The selector's periodic checks in a worker thread (service/perception/face_checks.py) and the
selector's use of their views."""

from __future__ import annotations

import threading

import numpy as np

from gazetable.core.types import FaceObservation, Frame, FrameSet
from gazetable.service.perception.face_checks import BackgroundChecks
from gazetable.service.perception.selector import CameraSelector
from gazetable.service.pipeline_spec import start_workers

CAMS = ("face_right", "face_centre", "face_left")
IMG = np.zeros((8, 10, 3), np.uint8)


def obs(sid: str, frontal: float) -> FaceObservation:
    return FaceObservation(sensor_id=sid, t_ns=0, bbox_px=(0, 0, 100, 100), landmarks_px=np.zeros((478, 2)),
                           head_R_cam=np.eye(3), head_t_cam_mm=np.array([0, 0, 600.0]), quality=1.0,
                           eye_corners_px=np.zeros((2, 2, 2)), frontalness_deg=frontal)


def frameset(k: int, sensors: tuple[str, ...] = CAMS) -> FrameSet:
    return FrameSet(k, k * 33_333_333, {s: Frame(s, k, k * 33_333_333, IMG) for s in sensors})


def test_checks_run_in_their_own_thread_and_hand_back_each_view_once():
    seen: list[tuple[str, int, str]] = []

    def observe(sid: str, frame: Frame) -> tuple[FaceObservation | None, str]:
        seen.append((sid, frame.seq, threading.current_thread().name))
        return (obs(sid, 10.0), "") if sid != "face_left" else (None, "no face")
    checks = BackgroundChecks(observe)
    (thread,) = start_workers([checks])  # as the daemon starts the face stage's worker
    try:
        checks.submit(["face_left", "face_right", "not_in_set"], frameset(3))
        assert checks.wait_idle(2.0)
        res = checks.take()
        assert [(r.sensor_id, r.t_ref_ns, r.note) for r in res] == [("face_left", 3 * 33_333_333, "no face"),
                                                                     ("face_right", 3 * 33_333_333, "")]
        assert res[0].observation is None and res[1].observation.sensor_id == "face_right"
        assert all(name == "face-check" for _, _, name in seen) and [s for s, _, _ in seen] == ["face_left", "face_right"]
        assert checks.take() == []  # handed out once
        assert checks.stats() == {"submitted": 1, "replaced": 0, "done": 1, "errors": 0}
    finally:
        checks.close()
        thread.join(2.0)
    assert not any(t.name == "face-check" and t.is_alive() for t in threading.enumerate())


def test_a_busy_worker_keeps_only_the_newest_request_and_errors_are_counted():
    release, started = threading.Event(), threading.Event()

    def observe(sid: str, frame: Frame) -> tuple[FaceObservation | None, str]:
        if frame.seq == 1:
            started.set()
            release.wait(2.0)
        if frame.seq == 3:
            raise RuntimeError("broken frame")
        return obs(sid, 5.0), ""
    checks = BackgroundChecks(observe)
    (thread,) = start_workers([checks])
    try:
        checks.submit(["face_left"], frameset(1))
        assert started.wait(2.0)  # the worker is inside the first request
        checks.submit(["face_left"], frameset(2))
        checks.submit(["face_left"], frameset(3))  # replaces seq 2 before the worker is free
        assert checks.busy
        release.set()
        assert checks.wait_idle(2.0)
        res = checks.take()
        assert [r.t_ref_ns // 33_333_333 for r in res] == [1, 3]
        assert res[1].observation is None and "broken frame" in res[1].note
        assert checks.stats() == {"submitted": 3, "replaced": 1, "done": 2, "errors": 1}
    finally:
        checks.close()
        thread.join(2.0)


def test_selector_switches_on_a_clearly_better_checked_view_from_the_next_frameset():
    sel = CameraSelector(CAMS, check_period=5)
    sel.update({s: obs(s, f) for s, f in zip(CAMS, (40, 10, 38))}, ran=CAMS)  # detection
    assert sel.chosen == "face_centre" and sel.phase == "tracking"
    # a checked view better, but not by the switch margin: stays
    chosen, reason = sel.update({"face_centre": obs("face_centre", 10)}, ran=["face_centre"],
                                checked={"face_left": obs("face_left", 7)})
    assert chosen == "face_centre" and sel.chosen == "face_centre" and "background" not in reason
    # clearly better: this FrameSet keeps its own face, the next one tracks face_left
    chosen, reason = sel.update({"face_centre": obs("face_centre", 10)}, ran=["face_centre"],
                                checked={"face_left": obs("face_left", 2)})
    assert chosen == "face_centre" and sel.chosen == "face_left" and reason.startswith("background check")
    assert sel.cameras_to_run(list(CAMS), t_ns=0).run == ["face_left"]
    # past the tracked camera's limit any better checked view wins (no margin)
    sel.update({"face_left": obs("face_left", 30)}, ran=["face_left"], checked={"face_right": obs("face_right", 28)})
    assert sel.chosen == "face_right"
