"""Replay mode: scrub a stored session on a timeline and redraw the scene at that moment.

The session is read once into columns (SessionData); a slider position becomes an index by
binary search, so scrubbing costs the same at any point of a long session. While replaying,
live frames do not redraw the scene (the live state keeps updating underneath).
"""

from __future__ import annotations

import logging
import threading
import time
from typing import TYPE_CHECKING, Any

import numpy as np

from gazetable.web.sessiondata import SessionData
from gazetable.web.storeview import StoreViewError

if TYPE_CHECKING:
    from gazetable.web.dashboard.server import Dashboard

logger = logging.getLogger(__name__)


class ReplayPanel:
    """The GUI folder and logic of replay."""

    def __init__(self, dashboard: "Dashboard") -> None:
        self.dash = dashboard
        self.data: SessionData | None = None
        self.objects: list[dict[str, Any]] = []
        self._play_thread: threading.Thread | None = None
        gui = dashboard.server.gui
        with gui.add_folder("Replay", expand_by_default=False):
            self._sid = gui.add_number("Session id", initial_value=1, min=1, step=1)
            self._load = gui.add_button("Load session")
            self._slider = gui.add_slider("Time (s)", min=0.0, max=1.0, step=0.1, initial_value=0.0, disabled=True)
            self._play = gui.add_checkbox("Play", initial_value=False, disabled=True)
            self._leave = gui.add_button("Back to live", disabled=True)
            self._md = gui.add_markdown("Load a stored session to scrub through it.")
        self._load.on_click(lambda _: self.load(int(self._sid.value)))
        self._slider.on_update(lambda _: self.show(float(self._slider.value)))
        self._play.on_update(lambda _: self._toggle_play())
        self._leave.on_click(lambda _: self.leave())

    def load(self, session_id: int) -> bool:
        """Read a session from the store and enter replay at its start; False (with a message) if not."""
        if self.dash.view is None:
            self._md.content = "No store attached."
            return False
        try:
            data = self.dash.view.report_data(session_id)
            stored = self.dash.view.store.objects(session_id)
        except StoreViewError as exc:
            self._md.content = f"Cannot replay: {exc}"
            return False
        self.dash.view.audit(",".join(self.dash.viewers()) or "dashboard", "viewed_session", session_id=session_id,
                             detail="dashboard replay")
        if data.gaze_t_ns.size == 0 and data.att_t_ns.size == 0:
            self._md.content = f"Session {session_id} has no stored frames."
            return False
        self.data = data
        self.objects = [o.to_dict() for o in stored]
        for o in self.objects:
            o["label"] = data.label(o["object_id"])
        self.dash.replaying = True
        dur = max(data.duration_s(), 0.1)
        self._slider.max = round(dur, 1) + 0.1
        self._slider.disabled = self._play.disabled = self._leave.disabled = False
        self._slider.value = 0.0
        self.show(0.0)
        return True

    def state_at(self, t_s: float) -> dict[str, Any]:
        """Gaze ray, MAP target and posterior at ``t_s`` seconds into the loaded session."""
        d = self.data
        if d is None:
            raise RuntimeError("no session loaded for replay")
        t_ns = d.t0_ns() + int(t_s * 1e9)
        out: dict[str, Any] = {"t_ns": t_ns, "gaze_index": None, "map_target": None, "probability": 0.0}
        if d.gaze_t_ns.size:
            i = int(np.clip(np.searchsorted(d.gaze_t_ns, t_ns, side="right") - 1, 0, d.gaze_t_ns.size - 1))
            out.update(gaze_index=i, origin_mm=d.gaze_origin_mm[i], direction=d.gaze_direction[i],
                       confidence=float(d.gaze_confidence[i]), sensor=str(d.gaze_sensor[i]))
        if d.att_t_ns.size:
            j = int(np.clip(np.searchsorted(d.att_t_ns, t_ns, side="right") - 1, 0, d.att_t_ns.size - 1))
            out.update(map_target=str(d.att_target[j]), probability=float(d.att_probability[j]))
        return out

    def show(self, t_s: float) -> None:
        if self.data is None:
            return
        st = self.state_at(t_s)
        target = st["map_target"]
        posterior = {target: st["probability"]} if target else {}
        scene = self.dash.scene
        scene.update_objects(self.objects, posterior, target)
        i = st["gaze_index"]
        if i is not None:
            scene.update_head(st["origin_mm"], None)
            scene.update_gaze(st["origin_mm"], st["direction"], confidence=st["confidence"])
            # The heatmap shows everything looked at up to this moment.
            scene.reset_heatmap()
            d = self.data
            ok = np.all(np.isfinite(d.gaze_direction[: i + 1]), axis=1)
            scene.add_heat(d.gaze_origin_mm[: i + 1][ok], d.gaze_direction[: i + 1][ok])
            scene.push_heatmap()
        looking = self.data.label(target) if target else "-"
        self._md.content = (f"Session **{self.data.session_id}**, t = {t_s:.1f} s: looking at **{looking}**"
                            + (f" (camera {st['sensor']})" if i is not None else ""))

    def _toggle_play(self) -> None:
        if self._play.value and (self._play_thread is None or not self._play_thread.is_alive()):
            self._play_thread = threading.Thread(target=self._run_play, name="dashboard-replay", daemon=True)
            self._play_thread.start()

    def _run_play(self) -> None:
        step_s = 0.2
        while self._play.value and self.dash.replaying:
            nxt = float(self._slider.value) + step_s
            if nxt > self._slider.max:
                self._play.value = False
                break
            self._slider.value = round(nxt, 1)  # triggers show() through on_update
            time.sleep(step_s)

    def leave(self) -> None:
        self._play.value = False
        self.dash.replaying = False
        self.data = None
        self._slider.disabled = self._play.disabled = self._leave.disabled = True
        self.dash.scene.reset_heatmap()
        self._md.content = "Live."
