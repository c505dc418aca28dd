"""Calibration views from the twin and from live devices, the depth units' colour as stills.

A depth unit's colour views are captured at ``STILL_SCALE`` x its stream size (same aspect and
field of view, see calibration/stills.py), its depth at the stream size it is aligned to. On the
twin the boards are rendered through the scaled lens; a live OAK opens a second colour output
at the still size (``OakDevice.enable_stills``); the twin device renders its scene once more
through the scaled lens at the same scene time. Devices with neither (webcams, replays) keep
their stream frame.
"""

from __future__ import annotations

import dataclasses
import logging
import time
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from gazetable.calibration.board import BoardSpec, corner_points_mm
from gazetable.calibration.plan import aim_from_rig, capture_plan, seat_pose
from gazetable.calibration.stills import STILL_SCALE, camera_at_size, still_size
from gazetable.core.geometry import Pose
from gazetable.core.rig import Rig

logger = logging.getLogger(__name__)


def still_rig(rig: Rig, *, scale: float = STILL_SCALE) -> Rig:
    """``rig`` with each depth unit's lens at its still size (webcams unchanged)."""
    sensors = {sid: dataclasses.replace(s, camera=camera_at_size(
        s.camera, still_size((s.camera.width, s.camera.height), scale=scale), sensor_id=sid))
        if s.has_depth else s for sid, s in rig.sensors.items()}
    return dataclasses.replace(rig, sensors=sensors)


def twin_plan(rig: Rig, spec: BoardSpec, *, seed: int, kinds: tuple[str, ...]) -> list[tuple[str, Pose]]:
    """The capture plan's placements of ``kinds`` (and the board against the robot's face)."""
    plan = [(p.view_id, p.T_table_board)
            for p in capture_plan(spec, child_eye_mm=rig.child_eye_mm, seed=seed, aim=aim_from_rig(rig))]
    if "robot" in kinds and "robot" in rig.targets:  # board against the robot's face, face tilted up 40 deg
        R = seat_pose(spec, centre_mm=np.zeros(3), tilt_back_deg=40.0, yaw_deg=180.0).R
        centre = rig.targets["robot"].position_mm - 90.0 * R[:, 2]
        plan.append(("robot", Pose(R, centre - R @ [spec.width_mm / 2, spec.height_mm / 2, 0.0])))
    return [(vid, T) for vid, T in plan if any(vid == k or vid.startswith(k + "_") for k in kinds)]


def render_stills(rig: Rig, spec: BoardSpec, placements: list[tuple[str, Pose]], dst: Path, *, seed: int,
                  still_scale: float = STILL_SCALE, depth_noise_mm: float = 8.0, anchor_view: str = "table") -> int:
    """Render placements through the twin rig into ``dst/<sensor>/<view>.png`` (+ ``.depth.png``).

    Webcams at their size; depth units' colour at ``still_scale`` x the stream, their depth at the
    stream size (the bare table top for the anchor view, the board alone otherwise). Sensors that
    see fewer than 6 corners get no image. Returns the number of colour images written.
    """
    from gazetable.drivers.twin.board import BoardTexture, render_board, render_board_depth, render_table_depth

    tex = BoardTexture.charuco(squares_x=spec.squares_x, squares_y=spec.squares_y, square_mm=spec.square_mm,
                               marker_mm=spec.marker_mm, dictionary=spec.dictionary)
    stills = still_rig(rig, scale=still_scale)
    corners = corner_points_mm(spec)
    rng = np.random.default_rng(seed)
    n = 0
    for vid, T in placements:
        for sid, s in rig.sensors.items():
            cam = stills.sensors[sid].camera
            T_cb = s.T_table_sensor.inverse() @ T
            uv, ok = cam.project(T_cb.apply(corners))
            ok &= (uv[:, 0] >= 0) & (uv[:, 0] <= cam.width - 1) & (uv[:, 1] >= 0) & (uv[:, 1] <= cam.height - 1)
            if float(T_cb.R[:, 2] @ T_cb.t) <= 0 or ok.sum() < 6:
                continue  # not in this sensor's view (or its back): no render
            scale = cam.width / s.camera.width  # blur in the still's pixels: the same optics
            img, _, _ = render_board(tex, cam, T_cb, blur_sigma_px=scale * float(rng.uniform(0.3, 0.6)),
                                     noise_sigma=2.0, rng=rng, background_seed=seed)
            folder = dst / sid
            folder.mkdir(parents=True, exist_ok=True)
            cv2.imwrite(str(folder / f"{vid}.png"), img)
            if s.has_depth:
                depth = render_table_depth(s.camera, s.T_table_sensor.inverse(), table_size_mm=rig.table_size_mm,
                                           noise_mm=depth_noise_mm, rng=rng) if vid == anchor_view else \
                    render_board_depth(s.camera, T_cb, size_mm=(spec.width_mm, spec.height_mm),
                                       noise_mm=depth_noise_mm, rng=rng)
                cv2.imwrite(str(folder / f"{vid}.depth.png"), depth)
            n += 1
    logger.info("twin: rendered %d board images of %d placements into %s", n, len(placements), dst)
    return n


class StillGrabber:
    """One colour still per depth unit and view, from whatever the opened devices offer.

    ``prepare`` (before ``open``) asks OAKs for a still output; ``grab`` returns
    {sensor: BGR still} for the devices that have one: an OAK's newest still, or the twin
    device's scene rendered through the still lens at its current scene time.
    """

    def __init__(self, rig: Rig, *, scale: float = STILL_SCALE) -> None:
        self.rig = rig
        self.scale = scale
        self._stills = still_rig(rig, scale=scale)
        self._worlds: dict[int, Any] = {}

    def prepare(self, devices: list[Any]) -> None:
        for d in devices:
            if hasattr(d, "enable_stills") and d.sensor_id in self.rig.sensors:
                cam = self._stills.sensors[d.sensor_id].camera
                d.enable_stills(cam.width, cam.height)

    def grab(self, devices: list[Any], *, timeout_s: float = 2.0) -> dict[str, np.ndarray]:
        out: dict[str, np.ndarray] = {}
        for d in devices:
            if hasattr(d, "capture_still"):
                out[d.sensor_id] = d.capture_still(timeout_s)
            elif hasattr(d, "scenario") and hasattr(d, "scene_time_s"):
                out.update(self._twin_still(d))
        return out

    def _twin_still(self, dev: Any) -> dict[str, np.ndarray]:
        from gazetable.drivers.twin.world import TwinWorld

        sids = [sid for sid in dev.sensor_ids if self.rig.sensors[sid].has_depth]
        if not sids:
            return {}
        world = self._worlds.get(id(dev))
        if world is None:  # one renderer per twin device, through the still lenses
            world = self._worlds[id(dev)] = TwinWorld(dev.scenario, rig=self._stills, seed=dev.seed,
                                                      sensor_ids=sids, with_ids=False)
        t_s = dev.scene_time_s() if dev.realtime else dev._seq / dev.fps
        if dev.loop:
            t_s %= dev.scenario.duration_s
        frames = world.frames(t_s, seq=0, capture_ns=0)
        return {f.sensor_id: f.image for f in frames}

    def close(self) -> None:
        for w in self._worlds.values():
            w.close()
        self._worlds.clear()


def capture_view(devices: list[Any], *, settle_s: float,
                 stills: StillGrabber | None) -> dict[str, tuple[np.ndarray, np.ndarray | None]]:
    """Read every device for ``settle_s``; per sensor (colour, depth) of its newest frame, the colour
    replaced by a still where ``stills`` gets one (the depth stays the stream's, aligned to it)."""
    latest: dict[str, Any] = {}
    t_end = time.monotonic() + settle_s
    while time.monotonic() < t_end:
        for d in devices:
            for f in d.read(0.1):
                latest[f.sensor_id] = f
    still = stills.grab(devices) if stills is not None else {}
    return {sid: (still.get(sid, f.image), f.depth_mm) for sid, f in latest.items()}
