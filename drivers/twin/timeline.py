"""Evaluates a :class:`~.scenario.Scenario` at any scene time: head, eyes, lids, objects, LED,
the robot's head.

Deterministic from the seed: blinks (Poisson at the scenario's rate), head sway and the
default head share of a gaze shift are drawn once in the constructor. Cue reactions and the
emulated event box's commanded LED flashes are the only state added later
(:meth:`Timeline.add_cue`, :meth:`Timeline.add_flash`). What the child looks at (``looked_at``)
is the fixated object or target, or, for a point (``"point"``, a near-miss ``offset_deg``), the
object or target whose drawn volume holds it, else ``elsewhere``.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass

import numpy as np

from gazetable.core.geometry import Pose, normalize, yaw_pitch_deg
from gazetable.core.rig import Rig
from gazetable.core.types import ELSEWHERE
from gazetable.drivers.twin.eyes import EyeLooks, aim_eye, blink_closure, fick_rotation, upper_lid_offset_mm
from gazetable.drivers.twin.head import HeadModel
from gazetable.drivers.twin.scenario import Fixation, Scenario
from gazetable.drivers.twin.scene import SceneObject, SceneState

logger = logging.getLogger(__name__)

HEAD_MOVE_S = 0.35
HEAD_PITCH_SHARE = 0.55  # children bow the head for much of a look down at the table
MOVE_S = 1.0  # an object moved by the therapist slides for this long
ROBOT_MOVE_S = 0.6  # the robot's head turns (and leans) for this long
ROBOT_REST_R = np.diag([-1.0, -1.0, 1.0])  # the robot's head faces the child (-x), its left is -y
THERAPIST_HEAD_RADII_MM = np.array([80.0, 75.0, 105.0])  # as scene.py draws the therapist's head


@dataclass(frozen=True, slots=True)
class Moment:
    """What the timeline says about one instant, beyond the rendered state."""

    state: SceneState
    looked_at: str
    fixation_point_mm: np.ndarray | None
    in_saccade: bool
    blink: float
    present: bool
    visual_axes: dict[str, np.ndarray]     # table frame unit vectors
    optical_axes: dict[str, np.ndarray]
    eyeball_centres_mm: dict[str, np.ndarray]
    head_yaw_deg: float
    head_pitch_deg: float
    cue: dict | None
    robot_head: Pose | None = None  # T_table_robothead (x out of its face), when the rig has a robot


def _min_jerk(s: np.ndarray | float) -> np.ndarray | float:
    s = np.clip(s, 0.0, 1.0)
    return s ** 3 * (10 - 15 * s + 6 * s * s)


class Timeline:
    """Scene state of a scenario at time ``t_s`` (seconds since its start)."""

    def __init__(self, scenario: Scenario, *, rig: Rig, head: HeadModel, looks: EyeLooks, seed: int) -> None:
        self.sc, self.rig, self.head, self.looks = scenario, rig, head, looks
        rng = np.random.default_rng(np.random.SeedSequence([seed, 0x7153]))
        self.eye_mm = np.asarray(scenario.child_eye_mm if scenario.child_eye_mm is not None else rig.child_eye_mm, float)
        n = int(scenario.blink_rate_per_min / 60.0 * scenario.duration_s * 2 + 5)
        gaps = rng.exponential(60.0 / max(scenario.blink_rate_per_min, 1e-6), n) + 0.4
        rand_blinks = np.cumsum(gaps) if scenario.blink_rate_per_min > 0 else np.zeros(0)
        fixed = [e.t_s for e in scenario.events if e.kind == "blink"]
        self.blinks = np.sort(np.concatenate([rand_blinks, fixed]))
        self.sway_phase = rng.uniform(0, 2 * np.pi, 3)
        self.head_share = float(rng.uniform(0.3, 0.5))
        # The script repeats to fill the scenario; each fixation starts with its saccade.
        starts, t = [], 0.0
        while t < scenario.duration_s + 1.0:
            for f in scenario.script:
                starts.append((t, f))
                t += f.hold_s
        self.fix_starts = np.array([s for s, _ in starts])
        self.fixations = [f for _, f in starts]
        self.cue_fixations: list[tuple[float, Fixation, dict]] = []
        self.flashes: list[tuple[float, float]] = []  # commanded (on, off) scene times, in order
        for e in scenario.events:
            if e.kind == "cue":
                self.add_cue(e.t_s, who=e.who, target=e.target, cue_id=f"script-{e.t_s:g}", reacts=e.reacts,
                             delay_s=e.delay_s)
        self.robot_moves = [e for e in scenario.events if e.kind == "robot"]

    def add_cue(self, t_s: float, *, who: str, target: str, cue_id: str = "", reacts: bool | None = None,
                delay_s: float | None = None) -> None:
        """A cue at ``t_s``; a reacting child looks at ``target`` after the delay (default: the scenario's)."""
        info = {"t_s": t_s, "who": who, "target": target, "cue_id": cue_id,
                "reacts": self.sc.cue_mode == "react" if reacts is None else bool(reacts),
                "delay_s": self.sc.cue_delay_s if delay_s is None else float(delay_s)}
        self.cue_fixations.append((t_s, Fixation(target, self.sc.cue_hold_s), info))
        self.cue_fixations.sort(key=lambda c: c[0])

    def add_flash(self, t_on_s: float, duration_s: float) -> None:
        """The LED lit from ``t_on_s`` for ``duration_s`` (the emulated event box's ``$FLASH``)."""
        if duration_s <= 0:
            raise ValueError(f"flash duration must be > 0 s, got {duration_s}")
        self.flashes.append((t_on_s, t_on_s + duration_s))
        self.flashes.sort()

    def led_commanded(self, t_s: float) -> bool:
        """Whether a commanded flash lights the LED at ``t_s`` (a few flashes: a short scan)."""
        return any(on <= t_s < off for on, off in self.flashes)

    # -- pieces -------------------------------------------------------------------------------
    def objects_at(self, t_s: float) -> list[SceneObject]:
        out = []
        for o in self.sc.objects:
            pos = o.position_mm.copy()
            for e in self.sc.events:
                if e.kind == "move" and e.object_id == o.object_id and t_s > e.t_s:
                    pos = pos + (e.to_mm - pos) * float(_min_jerk((t_s - e.t_s) / MOVE_S))
            out.append(SceneObject(o.object_id, o.shape, o.size_mm, o.colour_rgb, pos, o.yaw_deg, o.index))
        return out

    def robot_head_at(self, t_s: float) -> Pose | None:
        """The robot's head pose: from facing the child at the rig's point, each robot event turns
        (and moves) it by a minimum-jerk motion of ``ROBOT_MOVE_S``."""
        tgt = self.rig.targets.get("robot")
        if tgt is None:
            return None
        now = np.zeros(5)  # yaw, pitch, offset x y z
        for e in self.robot_moves:
            if t_s <= e.t_s:
                break
            goal = np.r_[e.yaw_deg, e.pitch_deg, e.offset_mm if e.offset_mm is not None else np.zeros(3)]
            now = now + (goal - now) * float(_min_jerk((t_s - e.t_s) / ROBOT_MOVE_S))
        return Pose(ROBOT_REST_R @ fick_rotation(float(now[0]), float(now[1])),
                    np.asarray(tgt.position_mm, dtype=np.float64) + now[2:])

    def present_at(self, t_s: float) -> bool:
        present = True
        for e in self.sc.events:
            if e.t_s <= t_s and e.kind in ("leave", "return"):
                present = e.kind == "return"
        return present

    def _active(self, t_s: float) -> tuple[int, float, Fixation, dict | None]:
        """(index, start, fixation, cue info) of what the child does at ``t_s``."""
        for tc, fix, info in reversed(self.cue_fixations):
            start = tc + info["delay_s"]
            if info["reacts"] and start <= t_s < start + fix.hold_s:
                return -1, start, fix, info
        i = int(np.searchsorted(self.fix_starts, t_s, side="right") - 1)
        return i, float(self.fix_starts[max(i, 0)]), self.fixations[max(i, 0)], None

    def _centre(self, look_at: str, objects: dict[str, SceneObject], robot: Pose | None) -> np.ndarray:
        if look_at in objects:
            return objects[look_at].centre_mm()
        if look_at == "robot" and robot is not None:
            return robot.t.copy()
        c = np.asarray(self.rig.targets[look_at].position_mm, dtype=np.float64)
        return c + self.sc.therapist_offset_mm if self.rig.targets[look_at].kind == "therapist" else c

    def _point(self, fix: Fixation, objects: dict[str, SceneObject], head_R: np.ndarray, head_t: np.ndarray,
               robot: Pose | None = None) -> np.ndarray:
        if fix.look_at in objects or fix.look_at in self.rig.targets:
            c = self._centre(fix.look_at, objects, robot)
            if fix.offset_deg is None:
                return c
            # a near-miss: the direction from the eyes turned by [left, up], at the centre's distance
            to = c - self.eye_mm
            yaw, pitch = (float(a) for a in yaw_pitch_deg(to))
            d = fick_rotation(yaw + float(fix.offset_deg[0]), pitch + float(fix.offset_deg[1]))[:, 0]
            return self.eye_mm + d * float(np.linalg.norm(to))
        if fix.look_at == "point":
            return np.asarray(fix.point_mm, dtype=np.float64)
        d = fick_rotation(fix.eye_yaw_deg, fix.eye_pitch_deg)[:, 0]  # "ahead": relative to the head
        return head_t + head_R @ d * 1000.0

    def _head_angles(self, fix: Fixation, objects: dict[str, SceneObject], robot: Pose | None) -> tuple[float, float]:
        if fix.look_at == "ahead" or (fix.head_yaw_deg is not None and fix.head_pitch_deg is not None):
            return float(fix.head_yaw_deg or 0.0), float(fix.head_pitch_deg or 0.0)
        p = self._point(fix, objects, np.eye(3), self.eye_mm, robot)
        yaw, pitch = (float(a) for a in yaw_pitch_deg(p - self.eye_mm))
        return (fix.head_yaw_deg if fix.head_yaw_deg is not None else self.head_share * yaw,
                fix.head_pitch_deg if fix.head_pitch_deg is not None else HEAD_PITCH_SHARE * pitch)

    def _looked_at(self, fix: Fixation, point: np.ndarray, objects: dict[str, SceneObject], robot: Pose | None) -> str:
        if (fix.look_at in objects or fix.look_at in self.rig.targets) and fix.offset_deg is None:
            return fix.look_at
        for o in objects.values():
            if np.all(np.abs(point - o.centre_mm()) <= o.size_mm / 2.0 + 5.0):
                return o.object_id
        for tid, tgt in self.rig.targets.items():  # inside the head as the scene draws it
            if tgt.kind == "robot":
                r = float(np.max(tgt.size_mm)) / 2.0
                if np.linalg.norm(point - self._centre(tid, objects, robot)) <= r:
                    return tid
            elif tgt.kind == "therapist":
                rel = (point - self._centre(tid, objects, robot)) / THERAPIST_HEAD_RADII_MM
                if float(rel @ rel) <= 1.0:
                    return tid
        return ELSEWHERE

    # -- the whole instant ----------------------------------------------------------------------
    def at(self, t_s: float) -> Moment:
        objs = self.objects_at(t_s)
        by_id = {o.object_id: o for o in objs}
        state = SceneState(t_s, None, objects=objs, occluders=list(self.sc.occluders), led_on={})
        on = self.led_commanded(t_s)
        if self.sc.led_period_s > 0:
            led_phase = (t_s - self.sc.led_offset_s) % self.sc.led_period_s
            on |= t_s >= self.sc.led_offset_s and led_phase < self.sc.led_on_s
        state.led_on = {sid: on for sid in self.rig.sensors}
        present = self.present_at(t_s)
        robot = self.robot_head_at(t_s)
        state.robot_head = robot
        state.therapist_mm = next((self._centre(k, by_id, robot) for k, v in self.rig.targets.items()
                                   if v.kind == "therapist"), None)
        i, start, fix, cue = self._active(t_s)
        prev = self.fixations[i - 1] if i > 0 else (self.fixations[max(i, 0)] if cue is None else self._active(start - 1e-3)[2])
        # Head: a minimum-jerk move from the previous fixation's head angles.
        y1, p1 = self._head_angles(fix, by_id, robot)
        y0, p0 = self._head_angles(prev, by_id, robot)
        s = float(_min_jerk((t_s - start) / HEAD_MOVE_S))
        yaw, pitch = y0 + (y1 - y0) * s, p0 + (p1 - p0) * s
        sway = 2.0 * np.sin(2 * np.pi * np.array([0.21, 0.17, 0.13]) * t_s + self.sway_phase)
        R = fick_rotation(yaw, pitch)
        T = Pose(R, self.eye_mm + sway)
        centres = {e: T.apply(self.head.eyeball_centres_mm[e]) for e in ("left", "right")}
        target = self._point(fix, by_id, R, T.t, robot)
        before = self._point(prev, by_id, R, T.t, robot)
        mid = 0.5 * (centres["left"] + centres["right"])
        amp = float(np.degrees(np.arccos(np.clip(normalize(target - mid) @ normalize(before - mid), -1, 1))))
        sacc = fix.saccade_s if fix.saccade_s is not None else 0.021 + 0.0022 * amp
        w = float(_min_jerk((t_s - start) / max(sacc, 1e-3)))
        in_sacc = (t_s - start) < sacc and amp > 0.5
        closure = blink_closure(t_s, self.blinks)
        vis, opt = {}, {}
        for e in ("left", "right"):
            d = normalize((1 - w) * normalize(before - centres[e]) + w * normalize(target - centres[e]))
            R_he, va_head = aim_eye(R.T @ d, self.looks.kappa_dir(e))
            state.R_head_eye[e] = R_he
            state.lid_upper_mm[e] = upper_lid_offset_mm(R_he, eyeball_radius_mm=self.head.eyeball_radius_mm)
            state.lid_closure[e] = closure
            vis[e], opt[e] = R @ va_head, R @ R_he[:, 0]
        state.T_table_head = T if present else None
        looked = self._looked_at(fix, target, by_id, robot) if present and not in_sacc else ELSEWHERE
        return Moment(state, looked, target if present else None, in_sacc, closure, present, vis, opt, centres,
                      yaw, pitch, cue, robot)
