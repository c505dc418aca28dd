"""Seed 002 Section II-D: detection / tracking camera selection with hysteresis.

Detection stage: the face stage runs on every face camera and the best view wins. Tracking
stage: only the chosen camera runs, until its face is lost (then the others run in the same
FrameSet, so no frame is lost to the switch) or turns past that camera's limit, or a periodic
check finds another camera clearly better (by ``switch_margin_deg``, so no flapping); for those
two, only the cameras the current head pose predicts to be better are run. When the tracked
camera's frame is merely late or missing from a FrameSet, tracking holds (no camera runs, the
gaze is held) for up to ``hold_s`` of FrameSet time; only a longer gap runs the other cameras,
since running all three on a loaded host makes every following frame later still.

Views are scored in degrees of "badness": the head's frontalness to the camera plus penalties
for a missing eye, a small face and low landmark quality; lower is better.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass, field
from typing import Mapping

from gazetable.core.types import FaceObservation, FrameSet
from gazetable.service.stage import CameraRun, CheckReason, FrameContext, SelectorPhase

logger = logging.getLogger(__name__)



def view_cost_deg(obs: FaceObservation) -> float:
    """How bad a view is, in degree-equivalents (lower is better)."""
    cost = float(obs.frontalness_deg)
    if obs.eye_corners_px is None or any(obs.view.eye_missing):
        cost += 30.0
    if obs.view.too_small:
        cost += 40.0
    cost += 20.0 * (1.0 - max(0.0, min(1.0, obs.quality)))
    return cost


@dataclass(frozen=True, slots=True)
class CameraPlan:
    """The cameras the face stage runs first in a FrameSet; ``holding``: none, the tracked camera's
    frame is late and tracking holds."""

    run: list[str]
    holding: bool = False


@dataclass(frozen=True, slots=True)
class ExtraCameras:
    """The other cameras to run after the first ones: in this FrameSet (``inline``) or in the face
    stage's check worker (``deferred``), and why (``reason``: "lost" the face, head "past" the
    camera's limit, a "periodic" check; "" none)."""

    inline: list[str]
    deferred: list[str] = field(default_factory=list)
    reason: CheckReason = ""


@dataclass(slots=True)
class CameraSelector:
    """Which face cameras run (and which are checked) each FrameSet, and which one's face the gaze uses."""

    sensor_ids: tuple[str, ...]
    check_period: int = 10
    switch_margin_deg: float = 5.0
    frontal_limit_deg: Mapping[str, float] = field(default_factory=dict)
    default_limit_deg: float = 25.0
    hold_s: float = 0.1  # a late frame or two, not a lost camera; also the most the held gaze lags
    phase: SelectorPhase = "detection"
    chosen: str | None = None
    held: int = 0  # consecutive FrameSets held so far
    _since_check: int = 0
    _missing_since_ns: int | None = None
    _past_checked: tuple[str, float] | None = None  # (camera, frontalness) at the last past-the-limit check

    def __post_init__(self) -> None:
        if not self.sensor_ids:
            raise ValueError("camera selector: no face cameras configured")
        unknown = set(self.frontal_limit_deg) - set(self.sensor_ids)
        if unknown:
            raise ValueError(f"camera selector: frontal_limit_deg names unknown sensors {sorted(unknown)}")

    def limit_deg(self, sensor_id: str) -> float:
        return float(self.frontal_limit_deg.get(sensor_id, self.default_limit_deg))

    def cameras_to_run(self, available: tuple[str, ...] | list[str], *, t_ns: int | None = None) -> CameraPlan:
        """The cameras the face stage runs first this FrameSet (``t_ns``: its time; without it a
        missing tracked camera is not held)."""
        avail = [s for s in self.sensor_ids if s in available]
        if self.phase == "tracking" and self.chosen in avail:
            self._missing_since_ns = None
            return CameraPlan([self.chosen])  # type: ignore[list-item]
        if self.phase == "tracking" and t_ns is not None:
            if self._missing_since_ns is None or t_ns < self._missing_since_ns:
                self._missing_since_ns = t_ns
            if t_ns - self._missing_since_ns < self.hold_s * 1e9:
                return CameraPlan([], holding=True)  # its frame is late: hold rather than run every camera
        return CameraPlan(avail)

    def extra_cameras(self, faces: Mapping[str, FaceObservation], predicted_deg: Mapping[str, float],
                      available: tuple[str, ...] | list[str], *, holding: bool = False,
                      can_defer: bool = False) -> ExtraCameras:
        """After the tracking camera ran: which others to run, and whether now or in the check worker.

        All of them, now, when the face was lost. When the head is past the camera's limit, or a
        periodic check is due, only those the current head pose predicts to see the face more
        frontally (``predicted_deg``: each camera's angle to the head's forward axis, from the
        rig) -- by the switch margin for a periodic check -- so a check costs at most the
        camera(s) the head turns toward, not all of them. With ``can_defer`` (the face stage has
        a check worker) a periodic check is deferred to it: a lost face or a head past the limit
        needs the other views in this FrameSet.
        """
        if self.phase != "tracking" or self.chosen is None or holding:
            return ExtraCameras([])
        others = [s for s in self.sensor_ids if s in available and s != self.chosen and s not in faces]
        obs = faces.get(self.chosen)
        if obs is None:
            return ExtraCameras(others, reason="lost")
        due = self._since_check >= self.check_period - 1
        past = obs.frontalness_deg > self.limit_deg(self.chosen)
        last = self._past_checked
        if not past:
            self._past_checked = None
        elif last is not None and last[0] == self.chosen and obs.frontalness_deg < last[1] + self.switch_margin_deg:
            # checked at this turn already and no view was better: again only at the periodic
            # cadence or once the head turns further by the margin, not on every FrameSet it stays
            past = False
        if past:
            self._past_checked = (self.chosen, obs.frontalness_deg)
        if not (due or past):
            return ExtraCameras([])
        margin = 0.0 if past else self.switch_margin_deg
        better = [s for s in others if predicted_deg.get(s, -1.0) < obs.frontalness_deg - margin]
        if can_defer and not past:
            return ExtraCameras([], better, "periodic")
        return ExtraCameras(better, reason="past" if past else "periodic")

    def update(self, faces: Mapping[str, FaceObservation], *, ran: tuple[str, ...] | list[str] = (),
               checked: Mapping[str, FaceObservation] | None = None, holding: bool = False,
               check: CheckReason = "") -> tuple[str | None, str]:
        """Choose the camera for this FrameSet from the faces found (``ran``: cameras that ran;
        ``holding`` and ``check``: this FrameSet's plan and extra cameras' reason).

        ``checked``: other cameras' views from a background check of an earlier FrameSet; one
        clearly better (as a periodic check) becomes the tracked camera from the next FrameSet,
        this one keeps the current camera's face (the checked views are not of this FrameSet).
        """
        if holding and not faces:
            self.held += 1
            return self.chosen, f"holding {self.chosen}: no frame from it ({self.held} FrameSet(s))"
        self.held = 0
        was_check = check in ("past", "periodic") or len(ran) > 1 or len(faces) > 1 or self.phase == "detection"
        self._since_check = 0 if was_check else self._since_check + 1
        costs = {sid: view_cost_deg(obs) for sid, obs in faces.items()}
        if not costs:
            self._missing_since_ns = None
            prev, self.phase, self.chosen = self.chosen, "detection", None
            return None, "no face in any camera" + (f" (lost on {prev})" if prev else "")
        best = min(costs, key=costs.__getitem__)
        cur = self.chosen
        if self.phase == "detection" or cur is None:
            self.phase, self.chosen = "tracking", best
            return best, f"detection: best view on {best} (frontal {faces[best].frontalness_deg:.0f} deg)"
        if cur not in costs:
            self.chosen, self._missing_since_ns = best, None
            return best, f"lost face on {cur}; switched to {best}"
        cand = {sid: view_cost_deg(o) for sid, o in (checked or {}).items() if sid != cur and sid in self.sensor_ids}
        if cand:
            b = min(cand, key=cand.__getitem__)
            past = faces[cur].frontalness_deg > self.limit_deg(cur)
            if (past and cand[b] < costs[cur]) or cand[b] + self.switch_margin_deg < costs[cur]:
                self.chosen = b
                return cur, (f"background check: {b} better than {cur} ({cand[b]:.0f} vs {costs[cur]:.0f} deg); "
                             f"{b} from the next FrameSet")
        if faces[cur].frontalness_deg > self.limit_deg(cur) and costs[best] < costs[cur]:
            self.chosen = best
            return best, (f"head pose past {cur}'s limit ({faces[cur].frontalness_deg:.0f} > "
                          f"{self.limit_deg(cur):.0f} deg); switched to {best}")
        if best != cur and costs[best] + self.switch_margin_deg < costs[cur]:
            self.chosen = best
            return best, f"periodic check: {best} clearly better than {cur}"
        return cur, f"tracking on {cur}"

    def reset(self) -> None:
        self.phase, self.chosen, self._since_check = "detection", None, 0
        self._past_checked = None
        self.held, self._missing_since_ns = 0, None


class SelectorStage:
    """Pipeline stage: fills ``ctx.selected_sensor``, ``ctx.selection_reason`` and ``ctx.selector_phase``
    from the faces and what the face stage ran (``ctx.camera_run``)."""

    name = "selector"

    def __init__(self, selector: CameraSelector) -> None:
        self.selector = selector

    def process(self, frameset: FrameSet, ctx: FrameContext) -> None:
        run = ctx.camera_run or CameraRun()
        sensor, reason = self.selector.update(ctx.faces, ran=run.ran, checked=run.checked, holding=run.holding,
                                              check=run.check)
        ctx.selected_sensor = sensor
        ctx.selection_reason = reason
        ctx.selector_phase = self.selector.phase

    def close(self) -> None:
        pass
