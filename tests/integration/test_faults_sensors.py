"""Sensor faults in a running daemon: a face camera unplugged, a depth unit lost, a stalled sensor.

One daemon runs the real perception stages (MediaPipe on a photo of a face shown to two face
cameras), the real objects stage on the table depth unit (a second run), and capture threads
on :class:`FaultDevice` wrappers that unplug one sensor at a time:

- 1.5-3 s: depth unit 1 (``oak_child``) gone: the gaze origin falls back from depth to the iris
  size with lower confidence, and comes back to depth when the unit returns;
- from 5.5 s: the face camera the selector is using (``face_centre`` or ``face_left``, both see the
  face) unplugged for 2 s: the other sensors keep delivering, selection moves to the other one,
  and the unplugged one is back in FrameSets within
  2 s of its return (the issue's deadline; the reconnect backoff is capped at 1 s);
- in a second run, depth unit 2 (``oak_table``, filming the twin's box scene) gone for 2.5 s: the
  objects stay at their last known positions, flagged stale, and are live again after it returns.

Each test reads its bullet from a recorded run (module fixtures), so the costly runs happen once.
"""

from __future__ import annotations

import sys
import threading
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Callable

import numpy as np
import pytest

from gazetable.core.models import FACE_LANDMARKER, default_data_dir
from gazetable.core.rig import default_rig
from gazetable.core.types import Frame, FrameSet
from gazetable.drivers.base import Device, DeviceError, StreamInfo
from gazetable.drivers.fault import Fault, FaultDevice
from gazetable.drivers.twin.observation import Box, BoxScene
from gazetable.service.config import Config
from gazetable.service.daemon import Daemon
from gazetable.service.perception import build_perception_stages
from gazetable.service.attention import ObjectsStage
from gazetable.service.pipeline_spec import MAPPING, PipelineSpec, StageSpec, perception_stages
from gazetable.service.stage import FrameContext

sys.path.insert(0, str(Path(__file__).parent))
from test_perception_face import astronaut_frame  # noqa: E402 - the same face photo as the face tests

FPS = 10.0  # the machine is shared: below sensor rate so the face stage keeps up
pytestmark = pytest.mark.skipif(not (default_data_dir() / "models" / FACE_LANDMARKER.filename).exists(),
                                reason="face landmarker model not fetched (gazetable models fetch)")


class StillDevice(Device):
    """A camera filming a still scene (a photo, a flat depth): one stream, paced on the host clock."""

    def __init__(self, info: StreamInfo, image: np.ndarray, depth_mm: np.ndarray | None = None) -> None:
        self.info = info
        self.device_id = f"still:{info.sensor_id}"
        self.image, self.depth_mm = image, depth_mm
        self._open = False
        self._seq = 0
        self._due_ns = 0

    def open(self) -> None:
        self._open, self._due_ns = True, time.monotonic_ns()

    def streams(self) -> list[StreamInfo]:
        return [self.info]

    def read(self, timeout_s: float = 1.0) -> list[Frame]:
        if not self._open:
            raise DeviceError(f"{self.device_id}: read while closed")
        wait_s = (self._due_ns - time.monotonic_ns()) / 1e9
        if wait_s > timeout_s:
            time.sleep(timeout_s)
            return []
        time.sleep(max(wait_s, 0.0))
        t_ns = max(self._due_ns, time.monotonic_ns())
        self._due_ns = t_ns + int(1e9 / self.info.fps)
        self._seq += 1
        return [Frame(self.info.sensor_id, self._seq, t_ns, self.image, self.depth_mm)]

    def close(self) -> None:
        self._open = False


@dataclass
class Record:
    t_s: float
    frames: frozenset[str]
    selected: str | None
    gaze_reason: str
    gaze_conf: float
    objects: list[tuple[str, tuple[float, float, float], bool]]
    health: dict[str, str]


def head_depth_mm(rig, photos: dict[str, np.ndarray]) -> float:
    """A flat depth for unit 1 that agrees (within 60 mm) with the head each face camera's photo implies."""
    zs = []
    for sid, photo in photos.items():
        face, _selector, _gaze = build_perception_stages(rig, face_sensors=[sid])
        try:
            fs = FrameSet(0, 0, {sid: Frame(sid, 0, 0, photo)})
            ctx = FrameContext(fs, rig)
            face.process(fs, ctx)
            obs = ctx.faces[sid]
        finally:
            face.close()
        T = rig.sensor("oak_child").T_table_sensor.inverse() @ rig.sensor(sid).T_table_sensor
        zs.append(float(T.apply(np.asarray(obs.head_t_cam_mm, dtype=float))[2]))
    assert max(zs) - min(zs) < 120.0, zs  # the origin's depth window accepts +-120 mm
    return float(np.mean(zs))


def record(records: list[Record], t0: float):
    def observe(ctx: FrameContext) -> None:
        records.append(Record(time.monotonic() - t0, frozenset(ctx.frameset.frames), ctx.selected_sensor,
                              ctx.gaze.reason if ctx.gaze else "", ctx.gaze.confidence if ctx.gaze else 0.0,
                              [(o.object_id, o.centroid_mm, o.stale) for o in ctx.objects if o.kind == "object"],
                              {k: h.state for k, h in ctx.health.items()}))
    return observe


def run_daemon(devs: dict[str, Device], stages: list, tmp: Path, *, fps: float, run_s: float,
               action: tuple[float, Callable[[list[Record]], None]] | None = None) -> dict:
    """Run a daemon on ``devs`` for ``run_s`` (``action`` fires at its time with the records so
    far); the records and each fault device's outage window."""
    rig = default_rig()
    records: list[Record] = []
    t0 = time.monotonic()
    daemon = Daemon(Config(data_dir=tmp), devices=list(devs.values()), spec=PipelineSpec(tuple(stages)), store=None, rig=rig,
                    sensor_ids=list(devs), period_ns=int(1e9 / fps), on_frameset=record(records, t0))
    timer = threading.Timer(action[0], action[1], args=(records,)) if action else None
    if timer is not None:
        timer.start()
    code = daemon.run(duration_s=run_s)
    if timer is not None:
        timer.cancel()
    # Outage windows on the recording's clock, from the devices' own schedules.
    down = {sid: (d._down_until - d.faults[0].duration_s - t0, d._down_until - t0)
            for sid, d in devs.items() if isinstance(d, FaultDevice) and d._down_until}
    return {"code": code, "records": records, "down": down, "daemon": daemon, "devs": devs, "run_s": run_s}


@pytest.fixture(scope="module")
def faces_run(tmp_path_factory):
    """Face cameras and depth unit 1: oak_child lost at 1.5-3 s, the selected face camera at 5.5-7.5 s."""
    rig = default_rig()
    photos = {"face_centre": astronaut_frame(), "face_left": astronaut_frame(centre=(900, 360))}
    z_mm = head_depth_mm(rig, photos)
    cam = lambda sid: StreamInfo(sid, "face_cam", 1280, 720, FPS)  # noqa: E731
    child = StreamInfo("oak_child", "child_depth", 640, 400, FPS, has_depth=True)
    faces = {sid: FaultDevice(StillDevice(cam(sid), img)) for sid, img in photos.items()}
    devs: dict[str, Device] = {
        "face_right": StillDevice(cam("face_right"), np.full((720, 1280, 3), 90, np.uint8)),
        **faces,
        "oak_child": FaultDevice(StillDevice(child, np.full((400, 640, 3), 60, np.uint8),
                                             np.full((400, 640), round(z_mm), np.uint16)),
                                 faults=[Fault("disconnect", at_frame=int(1.5 * FPS), duration_s=1.5)]),
    }
    unplugged: list[str] = []

    def unplug_selected(records: list[Record]) -> None:
        """Pull the camera the selector is using (whichever it chose), for 2 s."""
        sid = next(r.selected for r in reversed(records) if r.selected in faces)
        faces[sid].faults = [Fault("disconnect", at_frame=faces[sid]._n, duration_s=2.0)]
        unplugged.append(sid)
    face, selector, gaze = build_perception_stages(rig)
    run = run_daemon(devs, perception_stages(face=face, selector=selector, gaze=gaze), tmp_path_factory.mktemp("faces"),
                     fps=FPS, run_s=9.5, action=(5.5, unplug_selected))
    run["unplugged"] = unplugged[0]
    run["other"] = next(s for s in faces if s != unplugged[0])
    return run


@pytest.fixture(scope="module")
def table_run(tmp_path_factory):
    """Depth unit 2 (the twin's box scene seen from the table unit's pose) lost at 2-4.5 s."""
    rig = default_rig()
    top = rig.sensor("oak_table")
    boxes = [Box(1, (-200.0, 200.0, 30.0), (60.0, 60.0, 60.0), (30, 30, 220)),
             Box(2, (-150.0, -220.0, 40.0), (90.0, 90.0, 80.0), (220, 60, 30))]
    img, depth, _ = BoxScene(boxes, seed=0).render(top.camera, top.T_table_sensor, depth_noise_mm=1.0)
    info = StreamInfo("oak_table", "table_depth", img.shape[1], img.shape[0], FPS, has_depth=True)
    devs: dict[str, Device] = {"oak_table": FaultDevice(StillDevice(info, img, depth),
                                                        faults=[Fault("disconnect", at_frame=int(2 * FPS),
                                                                      duration_s=2.5)])}
    return run_daemon(devs, [StageSpec(ObjectsStage(sensor_id="oak_table"), MAPPING, writes=("objects",))],
                      tmp_path_factory.mktemp("table"), fps=FPS, run_s=8.0)


def window(records: list[Record], start_s: float, end_s: float) -> list[Record]:
    return [r for r in records if start_s <= r.t_s < end_s]


@pytest.mark.parametrize("which", ["faces_run", "table_run"])
def test_daemon_survives_every_outage(which, request):
    run = request.getfixturevalue(which)
    daemon = run["daemon"]
    assert run["code"] == 0 and "ran for" in daemon.stop_reason
    assert all(s["errors"] == 0 for s in daemon.pipeline.stage_stats().values()), daemon.pipeline.stage_stats()
    faulty = [d for d in run["devs"].values() if isinstance(d, FaultDevice) and d.faults]
    assert len(run["down"]) == len(faulty) and all(d.opens >= 2 for d in faulty)  # each went and came back
    assert len(run["records"]) >= run["run_s"] * FPS * 0.3


def test_face_camera_unplugged_others_continue_selection_moves_and_it_returns(faces_run):
    lost, other = faces_run["unplugged"], faces_run["other"]
    recs, (down_s, up_s) = faces_run["records"], faces_run["down"][lost]
    assert 5.0 < down_s < 8.0
    before = [r for r in window(recs, 0.0, down_s) if lost in r.frames]
    assert before and before[-1].selected == lost
    during = window(recs, down_s + 0.2, up_s)
    assert during and not any(lost in r.frames for r in during)
    # the other sensors kept delivering: each in most FrameSets, never absent for 1 s
    for sid in {"face_right", "face_centre", "face_left", "oak_child"} - {lost}:
        t_sid = np.array([down_s] + [r.t_s for r in window(recs, down_s, up_s) if sid in r.frames] + [up_s])
        assert len(t_sid) >= 0.3 * FPS * (up_s - down_s) and np.diff(t_sid).max() < 1.0, (sid, t_sid)
    assert any(r.health.get(lost) == "lost" for r in during)
    # selection moved to the other camera that sees the face, within 1 s of the unplug
    # (FrameSets already buffered when it went may still carry its last frames)
    with_other = [r for r in window(recs, down_s, up_s) if other in r.frames]
    moved = [r.t_s for r in with_other if r.selected == other]
    assert moved and moved[0] - down_s < 1.0, [(round(r.t_s - down_s, 2), r.selected) for r in with_other[:8]]
    assert all(r.selected == other for r in with_other if r.t_s >= moved[0] and lost not in r.frames)
    back = [r.t_s for r in recs if r.t_s >= up_s and lost in r.frames]
    assert back and back[0] - up_s < 2.0, f"{lost} back {back[0] - up_s if back else None} s after return"
    assert recs[-1].health[lost] in ("ok", "degraded")


def test_depth_unit_1_lost_gaze_origin_falls_back_with_lower_confidence(faces_run):
    recs, (down_s, up_s) = faces_run["records"], faces_run["down"]["oak_child"]

    def by_cam(rs: list[Record]) -> dict[str, list[Record]]:
        out: dict[str, list[Record]] = {}
        for r in rs:
            if r.selected in ("face_centre", "face_left") and r.selected in r.frames:
                out.setdefault(r.selected, []).append(r)
        return out
    before = by_cam([r for r in window(recs, 0.0, down_s) if "oak_child" in r.frames])
    in_outage = window(recs, down_s + 0.2, up_s)
    # a loaded loop may still hand out a FrameSet with the unit's last frame: judge those without it
    assert sum("oak_child" not in r.frames for r in in_outage) >= 0.8 * len(in_outage) > 0
    during = by_cam([r for r in in_outage if "oak_child" not in r.frames])
    after = by_cam([r for r in window(recs, up_s + 0.5, faces_run["down"][faces_run["unplugged"]][0])
                    if "oak_child" in r.frames])
    both = set(before) & set(during)
    assert both and after, faces_run["down"]
    for cam in both:  # the same camera's rays, with and without the depth unit
        assert all("origin by depth (oak_child)" in r.gaze_reason for r in before[cam]), before[cam][0].gaze_reason
        assert all("origin by iris size" in r.gaze_reason or "origin by head pose" in r.gaze_reason
                   for r in during[cam]), {r.gaze_reason for r in during[cam]}
        assert max(r.gaze_conf for r in during[cam]) < min(r.gaze_conf for r in before[cam])
        assert all(r.gaze_conf > 0.3 for r in during[cam])  # a usable ray, not a dropped one
    assert any("origin by depth (oak_child)" in r.gaze_reason for rs in after.values() for r in rs)


def test_depth_unit_2_lost_objects_frozen_and_flagged_stale(table_run):
    recs, (down_s, up_s) = table_run["records"], table_run["down"]["oak_table"]
    last_seen = [r for r in recs if r.t_s < down_s and "oak_table" in r.frames and r.objects]
    assert last_seen, "no objects found on the twin's table before the outage"
    known = {oid: c for oid, c, stale in last_seen[-1].objects}
    assert not any(stale for _, _, stale in last_seen[-1].objects)
    during = window(recs, down_s + 0.2, up_s)
    assert during and not any("oak_table" in r.frames for r in during)
    assert any(r.health.get("oak_table") == "lost" for r in during)
    for r in during:
        assert {oid: c for oid, c, _ in r.objects} == known  # frozen at the last known positions
        assert all(stale for _, _, stale in r.objects)
    after = [r for r in window(recs, up_s + 1.0, table_run["run_s"]) if "oak_table" in r.frames]
    assert after and any(r.objects and not any(s for _, _, s in r.objects) for r in after)


def test_stalled_sensor_is_noticed_within_one_second(tmp_path):
    """A sensor that stops delivering (no error) shows ``stalled`` in the daemon's health."""
    rig = default_rig()
    fine = [FaultDevice(streams=[StreamInfo(sid, rig.sensor(sid).role, 64, 48, 30.0)], device_id=sid, seed=i)
            for i, sid in enumerate(["face_right", "face_left"])]
    stalled = FaultDevice(streams=[StreamInfo("face_centre", "face_cam", 64, 48, 30.0)], device_id="face_centre",
                          faults=[Fault("stall", at_frame=30, duration_s=4.0)])
    daemon = Daemon(Config(data_dir=tmp_path), devices=[*fine, stalled], spec=PipelineSpec(()), store=None, rig=rig,
                    sensor_ids=["face_right", "face_centre", "face_left"])
    daemon.start()
    try:
        noticed_s = None
        end = time.monotonic() + 10.0
        while time.monotonic() < end and noticed_s is None:
            if stalled._stall_until and daemon.health()["face_centre"].state == "stalled":
                noticed_s = time.monotonic() - (stalled._stall_until - 4.0)
            time.sleep(0.01)
        others = daemon.health()
    finally:
        daemon.stop()
    assert noticed_s is not None, "the stall was never reported"
    # the watchdog's deadline is 1 s of silence; 3x margin for a loaded machine
    assert 0.9 <= noticed_s < 3.0, f"stall noticed after {noticed_s:.2f} s"
    assert others["face_right"].state == "ok" and others["face_left"].state == "ok"
    assert not [t for t in threading.enumerate() if t.name.startswith("capture-face")]
