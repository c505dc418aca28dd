"""The live side of the dashboard: a snapshot of the latest FrameContext, and the stage that feeds it.

``DashboardStage`` runs last in the pipeline. It copies what the dashboard shows out of the
context (cheap: no images unless the session allows video) and hands it to the Dashboard,
which redraws at most ``max_rate_hz`` so a 30 fps pipeline never waits on the browser.
``LiveState.snapshot()`` is also the API's ``state_provider``; with a rig it carries the live
panel's view (web/dashboard/panel.py) under ``"panel"``.
"""

from __future__ import annotations

import logging
import threading
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any

import cv2
import numpy as np

from gazetable.core.rig import Rig
from gazetable.core.types import FrameSet
from gazetable.service.stage import FrameContext
from gazetable.web.dashboard.panel import PanelState
from gazetable.web.palette import ColourBook

if TYPE_CHECKING:
    from gazetable.web.dashboard.server import Dashboard

logger = logging.getLogger(__name__)

THUMB_WIDTH_PX = 240
MAX_FRAME_GAP_S = 0.25


@dataclass(slots=True)
class LiveFrame:
    """What one FrameContext contributes to the dashboard."""

    t_ns: int
    selected_sensor: str | None = None
    selection_reason: str = ""
    map_target: str | None = None
    posterior: dict[str, float] = field(default_factory=dict)
    objects: list[dict[str, Any]] = field(default_factory=list)
    health: dict[str, dict[str, Any]] = field(default_factory=dict)
    stage_faults: dict[str, dict[str, Any]] = field(default_factory=dict)  # stages that raised (errors, last one)
    gaze_origin_mm: np.ndarray | None = None
    gaze_direction: np.ndarray | None = None
    gaze_confidence: float = 0.0
    head_mm: np.ndarray | None = None
    head_R: np.ndarray | None = None
    thumbnail: np.ndarray | None = None
    episodes: list[dict[str, Any]] = field(default_factory=list)


def live_frame(ctx: FrameContext, *, with_thumbnail: bool) -> LiveFrame:
    """Extract a LiveFrame from a filled context (the head pose is moved into the table frame)."""
    fr = LiveFrame(t_ns=int(ctx.frameset.t_ref_ns), selected_sensor=ctx.selected_sensor,
                   selection_reason=ctx.selection_reason,
                   objects=[o.to_dict() for o in ctx.objects], health={k: h.to_dict() for k, h in ctx.health.items()},
                   stage_faults={k: f.as_dict() for k, f in ctx.stage_faults.items()},
                   episodes=[e.to_dict() for e in ctx.episodes])
    if ctx.attention is not None:
        fr.map_target = ctx.attention.map_target
        fr.posterior = dict(ctx.attention.posterior)
    if ctx.gaze is not None and ctx.gaze.source != "none":
        fr.gaze_origin_mm = np.asarray(ctx.gaze.origin_mm, float)
        fr.gaze_direction = np.asarray(ctx.gaze.direction, float)
        fr.gaze_confidence = float(ctx.gaze.confidence)
    face = ctx.faces.get(ctx.selected_sensor or "")
    if face is not None and ctx.selected_sensor in ctx.rig.sensors:
        T = ctx.rig.sensors[ctx.selected_sensor].T_table_sensor
        fr.head_mm = T.apply(np.asarray(face.head_t_cam_mm, float).reshape(1, 3))[0]
        fr.head_R = T.R @ np.asarray(face.head_R_cam, float)
    elif fr.gaze_origin_mm is not None:
        fr.head_mm = fr.gaze_origin_mm
    if with_thumbnail and ctx.selected_sensor in ctx.frameset.frames:
        img = ctx.frameset.frames[ctx.selected_sensor].image
        h, w = img.shape[:2]
        small = cv2.resize(img, (THUMB_WIDTH_PX, max(1, round(h * THUMB_WIDTH_PX / w))), interpolation=cv2.INTER_AREA)
        fr.thumbnail = small[:, :, ::-1].copy()  # viser wants RGB
    return fr


class LiveState:
    """The latest frame, the session, and live dwell per target; thread-safe."""

    def __init__(self, rig: Rig | None = None, *, colours: ColourBook | None = None) -> None:
        self._lock = threading.Lock()
        self.panel = PanelState(rig, colours=colours) if rig is not None else None
        self.frame: LiveFrame | None = None
        self.session_id: int | None = None
        self.child_code: str | None = None
        self.allow_video = False
        self.dwell_s: dict[str, float] = {}
        self._last_t_ns: int | None = None
        self._renamed: dict[str, str] = {}

    def set_session(self, session_id: int | None, child_code: str | None, *, allow_video: bool = False) -> None:
        with self._lock:
            self.session_id, self.child_code, self.allow_video = session_id, child_code, allow_video
            self.dwell_s = {}
            self._last_t_ns = None
        if self.panel is not None:
            self.panel.reset()

    def update(self, fr: LiveFrame) -> None:
        with self._lock:
            if self._renamed:
                fr.objects = self._overlay(fr.objects)
            if self._last_t_ns is not None and fr.map_target:
                dt = (fr.t_ns - self._last_t_ns) / 1e9
                if 0.0 < dt <= MAX_FRAME_GAP_S:
                    self.dwell_s[fr.map_target] = self.dwell_s.get(fr.map_target, 0.0) + dt
            self._last_t_ns = fr.t_ns
            self.frame = fr
        if self.panel is not None:
            self.panel.update(t_ns=fr.t_ns, map_target=fr.map_target, objects=fr.objects, episodes=fr.episodes,
                              health=fr.health, gaze_seen=fr.gaze_origin_mm is not None)

    def relabel(self, object_id: str, label: str) -> None:
        """A rename shown at once, also on frames the pipeline made before the tracker had it
        (until a frame carries it from the tracker itself)."""
        with self._lock:
            self._renamed[object_id] = label
            if self.frame is not None:
                self.frame.objects = self._overlay(self.frame.objects)
        if self.panel is not None:
            self.panel.relabel(object_id, label)

    def _overlay(self, objects: list[dict[str, Any]]) -> list[dict[str, Any]]:
        out = []
        for o in objects:
            oid = str(o["object_id"])
            want = self._renamed.get(oid)
            if want is not None and o.get("label") == want:
                del self._renamed[oid]  # the tracker has it now
            out.append(o if want is None else dict(o, label=want))
        return out

    def snapshot(self) -> dict[str, Any]:
        """The API's live state (see web.models.StateOut)."""
        with self._lock:
            fr = self.frame
            out: dict[str, Any] = {"session_id": self.session_id, "child_code": self.child_code}
            if fr is not None:
                out.update(tracking_sensor=fr.selected_sensor, tracking_reason=fr.selection_reason,
                           map_target=fr.map_target, health=dict(fr.health), objects=list(fr.objects),
                           stage_faults=dict(fr.stage_faults))
        if self.panel is not None:
            out["panel"] = self.panel.view()
        return out

    def dwell(self) -> dict[str, float]:
        with self._lock:
            return dict(self.dwell_s)


class DashboardStage:
    """The pipeline's last stage: feeds the dashboard (never raises into the pipeline)."""

    name = "dashboard"

    def __init__(self, dashboard: "Dashboard") -> None:
        self.dashboard = dashboard

    def process(self, frameset: FrameSet, ctx: FrameContext) -> None:
        live = self.dashboard.live
        if ctx.session_id is not None and ctx.session_id != live.session_id:
            # a session the daemon started itself (or attached): the panels say so
            self.dashboard.set_session(ctx.session_id, ctx.child_code, allow_video=live.allow_video)
        fr = live_frame(ctx, with_thumbnail=live.allow_video and self.dashboard.wants_thumbnail())
        live.update(fr)
        self.dashboard.on_frame(fr)

    def close(self) -> None:
        logger.debug("dashboard stage closed")

