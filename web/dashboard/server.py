"""The Dashboard: a viser server on loopback with the scene, the therapist's panels and replay.

It is reached only through the API's proxy (``/dashboard/``, behind the login): viser listens
on 127.0.0.1 (moving to the next free port when taken) and answers only requests carrying the
per-start secret of :attr:`upstream` (see :mod:`~gazetable.web.dashboard.guard`).
Panels act through the same StoreView and Controls as the REST routes.
"""

from __future__ import annotations

import logging
import threading
import time
from typing import Any, Callable

import numpy as np

from gazetable.core.rig import Rig
from gazetable.core.types import Marker
from gazetable.web.dashboard.guard import start_viser
from gazetable.web.dashboard.live import LiveFrame, LiveState
from gazetable.web.dashboard.panel import live_panel_frame
from gazetable.web.dashboard.replay import ReplayPanel
from gazetable.web.dashboard.scene import SceneView
from gazetable.web.labels import LabelError, check_label
from gazetable.web.models import Controls
from gazetable.web.palette import ColourBook
from gazetable.web.storeview import StoreView, StoreViewError

logger = logging.getLogger(__name__)

MARKER_KINDS = ("trial_start", "prompt", "reward", "trial_end")


class Dashboard:
    """The live 3D dashboard.

    Args:
        rig: the rig in use (table, sensors, targets).
        view: store access for the session panel and replay (None: panels only show).
        controls: hooks into the running pipeline.
        port: the preferred viser port on ``host`` (viser moves on when it is taken).
        max_rate_hz: the most scene redraws per second (the pipeline may run faster).
        initial_camera_mm: (position, look_at) of the browser's first view, table frame.
    """

    def __init__(self, rig: Rig, *, view: StoreView | None = None, controls: Controls | None = None,
                 host: str = "127.0.0.1", port: int = 8090, max_rate_hz: float = 15.0,
                 initial_camera_mm: tuple[tuple[float, float, float], tuple[float, float, float]] | None = None) -> None:
        self.rig = rig
        self.view = view
        self.controls = controls or Controls()
        colours = ColourBook(rig.targets)  # one colour per target in the scene and the live panel
        self.live = LiveState(rig, colours=colours)
        self.min_period_s = 1.0 / max_rate_hz
        self._last_draw = float("-inf")
        self._last_heat = float("-inf")
        self._last_thumb = float("-inf")
        self._draw_lock = threading.Lock()
        self.replaying = False
        # Who has the dashboard open (set by whoever serves it); audit rows of panel reads name them.
        self.viewers: Callable[[], list[str]] = lambda: []
        self.server, self.upstream, self.guard = start_viser(host=host, port=port)
        self.server.gui.configure_theme(control_width="medium", show_logo=False)
        pos, look = initial_camera_mm or ((-1500.0, -900.0, 1100.0), (0.0, 0.0, 0.0))
        self.server.initial_camera.position = np.asarray(pos, float) / 1000.0
        self.server.initial_camera.look_at = np.asarray(look, float) / 1000.0
        self.scene = SceneView(self.server, rig, colours=colours)
        self._build_panels()
        self.replay = ReplayPanel(self)
        logger.info("dashboard (viser) started on loopback, reachable through the API's /dashboard/ only")

    @property
    def port(self) -> int:
        return int(self.server.get_port())

    def stop(self) -> None:
        self.server.stop()

    # -- panels --------------------------------------------------------------------------------
    def _build_panels(self) -> None:
        gui = self.server.gui
        self._live_panel = gui.add_html(live_panel_frame())  # the panel at the table (web/pages/live.py)
        with gui.add_folder("Session"):
            self._child = gui.add_text("Child code", initial_value="")
            self._video = gui.add_checkbox("Allow video", initial_value=False,
                                           hint="Show a thumbnail of the tracking camera during this session.")
            self._start = gui.add_button("Start session", color="green")
            self._stop = gui.add_button("Stop session", color="red")
            self._session_md = gui.add_markdown("No session running.")
            self._markers = gui.add_button_group("Marker", MARKER_KINDS)
        with gui.add_folder("Tracking"):
            self._tracking_md = gui.add_markdown("Waiting for frames.")
            self._thumb = gui.add_image(np.zeros((135, 240, 3), np.uint8), label="Tracking camera", visible=False)
        with gui.add_folder("Objects", expand_by_default=False):
            self._obj_pick = gui.add_dropdown("Object", ("-",), initial_value="-")
            self._obj_label = gui.add_text("New label", initial_value="")
            self._obj_rename = gui.add_button("Rename")
        with gui.add_folder("Dwell"):
            self._dwell_md = gui.add_markdown("_nothing looked at yet_")
        with gui.add_folder("Sensors"):
            self._health_md = gui.add_markdown("_no sensor reports yet_")
        self._start.on_click(lambda _: self._on_start())
        self._stop.on_click(lambda _: self._on_stop())
        self._markers.on_click(lambda ev: self._on_marker(str(ev.target.value)))
        self._obj_rename.on_click(lambda _: self.rename_object(str(self._obj_pick.value), self._obj_label.value))
        self._obj_ids: tuple[str, ...] = ()
        self._objects_drawn: list[dict[str, Any]] = []

    def rename_object(self, object_id: str, label: str) -> bool:
        """Label an object (stored with the running session, pushed to the pipeline)."""
        try:
            if object_id not in self._obj_ids:
                raise LabelError(f"pick an object on the table (got {object_id!r})")
            label = check_label(label, object_id=object_id, objects=self._objects_drawn)
        except LabelError as exc:
            self._say(f"Not renamed: {exc}.")
            return False
        sid = self.live.session_id
        if self.view is not None and sid is not None:
            self.view.label_object(sid, object_id, label)
        self.live.relabel(object_id, label)
        if self.controls.on_object_label is not None:
            self.controls.on_object_label(object_id, label)
        self._say(f"Object {object_id} is now **{label}**.")
        return True

    def _say(self, text: str) -> None:
        self._session_md.content = text

    def _on_start(self) -> None:
        if self.view is None:
            self._say("No store attached: sessions cannot start here.")
            return
        code = self._child.value.strip()
        try:
            sid = self.view.start_session(code, allow_video=bool(self._video.value))
        except (StoreViewError, ValueError) as exc:
            self._say(f"Not started: {exc}")
            return
        self.set_session(sid, code, allow_video=bool(self._video.value))
        if self.controls.on_session_start is not None:
            self.controls.on_session_start(sid, code, bool(self._video.value))

    def _on_stop(self) -> None:
        sid = self.live.session_id
        if self.view is None or sid is None:
            self._say("No session running.")
            return
        try:
            self.view.stop_session(sid)
        except StoreViewError as exc:
            self._say(f"Not stopped: {exc}")
            return
        if self.controls.on_session_stop is not None:
            self.controls.on_session_stop(sid)
        self.set_session(None, None)

    def _on_marker(self, kind: str) -> None:
        sid = self.live.session_id
        if self.view is None or sid is None:
            self._say("Start a session before adding markers.")
            return
        marker = Marker(t_ns=time.monotonic_ns(), kind=kind, source="api", note="dashboard")  # type: ignore[arg-type]
        try:
            self.view.add_marker(sid, marker)
        except StoreViewError as exc:
            self._say(f"Marker not stored: {exc}")
            return
        if self.controls.on_marker is not None:
            self.controls.on_marker(marker)
        self._say(f"Session {sid} ({self.live.child_code}): marker **{kind}** at {time.strftime('%H:%M:%S')}.")

    def set_session(self, session_id: int | None, child_code: str | None, *, allow_video: bool = False) -> None:
        """Tell the dashboard which session runs (the API's start/stop hooks call this too)."""
        self.live.set_session(session_id, child_code, allow_video=allow_video)
        self.scene.reset_heatmap()
        self._thumb.visible = bool(allow_video and session_id is not None)
        self._say("No session running." if session_id is None else
                  f"Session **{session_id}** for child **{child_code}** running"
                  f"{' (video allowed)' if allow_video else ''}.")

    # -- live updates --------------------------------------------------------------------------
    def wants_thumbnail(self) -> bool:
        return time.monotonic() - self._last_thumb >= 0.5

    def on_frame(self, fr: LiveFrame) -> None:
        """Redraw from a LiveFrame, throttled; skipped while replaying or when a draw is running."""
        now = time.monotonic()
        if self.replaying or now - self._last_draw < self.min_period_s or not self._draw_lock.acquire(blocking=False):
            return
        try:
            self._last_draw = now
            self.draw(fr)
            if now - self._last_heat >= 0.5:
                self._last_heat = now
                self.scene.push_heatmap()
            if fr.thumbnail is not None:
                self._last_thumb = now
                self._thumb.image = fr.thumbnail
            self._dwell_md.content = dwell_markdown(self.live.dwell(), fr.objects)
        finally:
            self._draw_lock.release()

    def draw(self, fr: LiveFrame) -> None:
        self._objects_drawn = fr.objects
        ids = tuple(sorted(str(o["object_id"]) for o in fr.objects))
        if ids != self._obj_ids:
            self._obj_ids = ids
            self._obj_pick.options = ids or ("-",)
        self.scene.update_objects(fr.objects, fr.posterior, fr.map_target)
        self.scene.update_head(fr.head_mm, fr.head_R)
        self.scene.update_gaze(fr.gaze_origin_mm, fr.gaze_direction, confidence=fr.gaze_confidence)
        looking = self.live.panel.label(fr.map_target) if self.live.panel and fr.map_target else "-"
        self._tracking_md.content = (f"**{fr.selected_sensor or 'no camera'}** tracks"
                                     f"{': ' + fr.selection_reason if fr.selection_reason else ''}.  \n"
                                     f"Looking at: **{looking}**")
        self._health_md.content = health_markdown(fr.health, fr.stage_faults)


def health_markdown(health: dict[str, dict[str, Any]], stage_faults: dict[str, dict[str, Any]] | None = None) -> str:
    """The sensors' states and, when a stage raised, the stages with their error counts and last error."""
    if not health:
        out = "_no sensor reports yet_"
    else:
        rows = [f"| {sid} | {h.get('state')} | {float(h.get('fps', 0.0)):.1f} | {h.get('drops', 0)} |"
                for sid, h in sorted(health.items())]
        out = "| sensor | state | fps | drops |\n|---|---|---|---|\n" + "\n".join(rows)
    if stage_faults:
        rows = [f"| {name} | {f.get('errors', 0)}{' (now)' if f.get('recent') else ''} | "
                f"{str(f.get('last_error', '')).replace('|', '/')[:80]} |" for name, f in sorted(stage_faults.items())]
        out += "\n\n| stage | errors | last error |\n|---|---|---|\n" + "\n".join(rows)
    return out


def dwell_markdown(dwell: dict[str, float], objects: list[dict[str, Any]]) -> str:
    if not dwell:
        return "_nothing looked at yet_"
    labels = {str(o["object_id"]): str(o.get("label") or o["object_id"]) for o in objects}
    rows = [f"| {labels.get(k, k)} | {v:.1f} |" for k, v in sorted(dwell.items(), key=lambda kv: -kv[1])]
    return "| target | dwell (s) |\n|---|---|\n" + "\n".join(rows)
