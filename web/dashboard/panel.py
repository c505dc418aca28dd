"""What the live panel at the table shows, kept up to date from the dashboard's frames.

Now: the target's label and colour, and whether it is eye contact. The last 60 s as bands of
targets. This session's counters from the episodes as they end (eye contact bouts and seconds,
joint attention successes, failures and mean latency, looks per object; the page adds the
stored corrections). Alerts: a camera or depth unit down (which, since when), the face not seen
for more than 3 s, no frames for more than 2 s. The view is plain data (``view()``); the panel
page renders it (web/pages/live.py).
"""

from __future__ import annotations

import collections
import datetime as _dt
import threading
import time
from typing import Any

from gazetable.core.rig import Rig
from gazetable.core.types import ELSEWHERE
from gazetable.web.palette import ColourBook, natural_key, text_colour

WINDOW_S = 60.0
FACE_LOST_S = 3.0
STALE_S = 2.0  # no frame through the pipeline for this long: the panel says so
DOWN_STATES = ("stalled", "lost")
EYE_CONTACT = ("robot", "therapist")
_KIND = {"face_cam": "camera", "child_depth": "depth unit", "table_depth": "depth unit"}


def _clock(wall_s: float) -> str:
    return _dt.datetime.fromtimestamp(wall_s).strftime("%H:%M:%S")


class PanelState:
    """Thread-safe: ``update`` from the pipeline's dashboard stage, ``view`` from web requests."""

    def __init__(self, rig: Rig, *, colours: ColourBook | None = None) -> None:
        self.rig = rig
        self._lock = threading.Lock()
        self._labels = {tid: (t.label or tid) for tid, t in rig.targets.items()}
        self._labels[ELSEWHERE] = "elsewhere"
        self.book = colours or ColourBook(rig.targets)
        self._down_since: dict[str, tuple[float, str]] = {}
        self.reset()

    def reset(self) -> None:
        """A new session: counters and the strip start again."""
        with self._lock:
            self._history: collections.deque[tuple[int, str]] = collections.deque()
            self.eye_contact_bouts = 0
            self.eye_contact_s = 0.0
            self.ja_success = 0
            self.ja_failure = 0
            self._ja_latency: list[float] = []
            self.looks: dict[str, int] = {}
            self._target: str | None = None
            self._last_t_ns: int | None = None
            self._face_t_ns: int | None = None

    def update(self, *, t_ns: int, map_target: str | None, objects: list[dict[str, Any]],
               episodes: list[dict[str, Any]], health: dict[str, dict[str, Any]], gaze_seen: bool) -> None:
        now = time.time()
        with self._lock:
            for o in objects:
                oid = str(o["object_id"])
                self._labels[oid] = str(o.get("label") or oid)
            self.book.add(str(o["object_id"]) for o in objects)
            self._target = map_target
            self._last_t_ns = t_ns
            if map_target is not None:
                self._history.append((t_ns, map_target))
            while self._history and t_ns - self._history[0][0] > WINDOW_S * 1e9:
                self._history.popleft()
            if gaze_seen or self._face_t_ns is None:
                self._face_t_ns = t_ns
            for e in episodes:
                self._count(e)
            for sid, h in health.items():
                state = str(h.get("state", ""))
                if state in DOWN_STATES:
                    self._down_since.setdefault(sid, (now, state))
                else:
                    self._down_since.pop(sid, None)

    def _count(self, e: dict[str, Any]) -> None:
        kind = e.get("kind")
        if kind == "eye_contact":
            self.eye_contact_bouts += 1
            self.eye_contact_s += float(e.get("duration_s") or 0.0)
        elif kind == "joint_attention":
            if e.get("success"):
                self.ja_success += 1
                if e.get("latency_s") is not None:
                    self._ja_latency.append(float(e["latency_s"]))
            else:
                self.ja_failure += 1
        elif kind == "fixation":
            t = str(e.get("target", ""))
            self.looks[t] = self.looks.get(t, 0) + 1

    def relabel(self, object_id: str, label: str) -> None:
        with self._lock:
            self._labels[object_id] = label

    def label(self, target: str) -> str:
        with self._lock:
            return self._labels.get(target, target)

    def target(self) -> str | None:
        with self._lock:
            return self._target

    def view(self) -> dict[str, Any]:
        """Everything the panel shows, as plain data."""
        colours, seen = self.book.colours(), self.book.seen()
        with self._lock:
            target = self._target
            bands = self._bands(colours)
            face_lost_s = ((self._last_t_ns - self._face_t_ns) / 1e9
                           if self._last_t_ns is not None and self._face_t_ns is not None else 0.0)
            alerts = [self._down_text(sid, since, state) for sid, (since, state) in sorted(self._down_since.items())]
            if face_lost_s > FACE_LOST_S:
                alerts.append(f"Face not seen for {face_lost_s:.0f} s")
            stale_s = (time.monotonic_ns() - self._last_t_ns) / 1e9 if self._last_t_ns is not None else 0.0
            if stale_s > STALE_S:  # frames stamped ahead of the host clock (a fast replay) never are
                alerts.append(f"No frames for {stale_s:.0f} s: what is shown is from then")
            colour = colours.get(target or "", "#999999")
            lat = self._ja_latency
            return {
                "target": target, "label": self._labels.get(target, target) if target else None,
                "colour": colour, "text_colour": text_colour(colour), "eye_contact": target in EYE_CONTACT,
                "bands": bands, "window_s": WINDOW_S, "alerts": alerts,
                "down": sorted(self._down_since), "face_lost_s": face_lost_s,
                "counters": {"eye_contact_bouts": self.eye_contact_bouts, "eye_contact_s": self.eye_contact_s,
                             "ja_success": self.ja_success, "ja_failure": self.ja_failure,
                             "ja_mean_latency_s": sum(lat) / len(lat) if lat else None,
                             "looks": dict(self.looks)},
                "targets": [{"id": t, "label": self._labels.get(t, t), "colour": colours.get(t, "#999999")}
                            for t in sorted(seen, key=lambda x: (x in self.rig.targets, natural_key(x)))
                            if t != ELSEWHERE],
                "labels": dict(self._labels),
            }

    def _bands(self, colours: dict[str, str]) -> list[dict[str, Any]]:
        """The last WINDOW_S as runs of one target: start and end in seconds before now."""
        if not self._history:
            return []
        end_ns = self._history[-1][0]
        out: list[dict[str, Any]] = []
        for t_ns, target in self._history:  # <= 60 s of frames, read twice a second: not per frame
            ago = (end_ns - t_ns) / 1e9
            if out and out[-1]["target"] == target:
                out[-1]["end_ago_s"] = ago
            else:
                if out:
                    out[-1]["end_ago_s"] = ago
                out.append({"target": target, "label": self._labels.get(target, target),
                            "colour": colours.get(target, "#999999"), "start_ago_s": ago, "end_ago_s": ago})
        return out

    def _down_text(self, sensor_id: str, since: float, state: str) -> str:
        spec = self.rig.sensors.get(sensor_id)
        kind = _KIND.get(spec.role, "sensor") if spec is not None else "sensor"
        return f"{kind.capitalize()} {sensor_id} {'down' if state == 'lost' else 'stalled'} since {_clock(since)}"


LIVE_PAGE = "/ui/live?embed=1"


def live_panel_frame(*, height_px: int = 520) -> str:
    """The live panel page in a frame, for the top of the dashboard's controls (same origin, so
    the login cookie goes with it and a correction knows who made it)."""
    return (f'<iframe id="gz-live-frame" src="{LIVE_PAGE}" title="At the table" '
            f'style="width:100%;height:{height_px}px;border:0;display:block"></iframe>')
