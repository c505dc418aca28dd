"""Episodes from the per-frame MAP target (issue 5 item 5).

- fixation: the same target held at least ``min_dwell_s`` (200 ms); hysteresis: a new target
  must win with posterior >= ``enter_p`` for ``min_dwell_s`` before the current one ends, and
  the current one is kept while its posterior stays >= ``exit_p``;
- eye_contact: a fixation on the robot head or the therapist;
- look_away: "elsewhere" held at least ``min_look_away_s``;
- joint_attention: after a cue naming a target, whether a fixation on it starts within
  ``window_s`` (5 s), with the latency from the cue. A success is a confirmed fixation (the
  prior learns from it); so is a fixation a therapist's ``reward`` marker confirms.

Captions (item 6, seed 000's point): a short sentence per fixation ("the red ball on your
left") from a template table another language can replace (a JSON object of format strings).
Side words are from the child's point of view (the table frame's +y is the child's left).
"""

from __future__ import annotations

import json
import logging
import string
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable, Mapping

from gazetable.core.types import ELSEWHERE, AttentionEstimate, Cue, Episode, Marker, TableObject

logger = logging.getLogger(__name__)

EYE_CONTACT_TARGETS = ("robot", "therapist")

ENGLISH: dict[str, str] = {
    "object": "the {label} {where}",
    "robot": "the robot",
    "therapist": "the therapist",
    "area": "the {label}",
    "elsewhere": "somewhere else",
    "left": "on your left",
    "right": "on your right",
    "near": "near you",
    "far": "in front of you",
    "centre": "in the middle",
}
REQUIRED = tuple(ENGLISH)


class CaptionTemplates:
    """Validated templates: every key present, only known placeholders."""

    def __init__(self, table: Mapping[str, str] | None = None, *, source: str = "<templates>") -> None:
        t = dict(ENGLISH if table is None else table)
        missing = [k for k in REQUIRED if k not in t]
        if missing:
            raise ValueError(f"{source}: caption templates lack {missing}")
        for k, v in t.items():
            if not isinstance(v, str):
                raise ValueError(f"{source}.{k}: expected a string, got {type(v).__name__}")
            names = {f for _, f, _, _ in string.Formatter().parse(v) if f}
            if not names <= {"label", "where"}:
                raise ValueError(f"{source}.{k}: unknown placeholder(s) {sorted(names - {'label', 'where'})}")
        self.table = t

    @staticmethod
    def from_json(path: str | Path) -> "CaptionTemplates":
        p = Path(path)
        try:
            data = json.loads(p.read_text(encoding="utf-8"))
        except (OSError, json.JSONDecodeError) as exc:
            raise ValueError(f"{p}: cannot read caption templates: {exc}") from None
        if not isinstance(data, dict):
            raise ValueError(f"{p}: expected a JSON object of templates")
        return CaptionTemplates(data, source=str(p))

    def where(self, obj: TableObject) -> str:
        x, y, _ = obj.centroid_mm
        if y > 120.0:
            return self.table["left"]
        if y < -120.0:
            return self.table["right"]
        if x < -350.0:
            return self.table["near"]
        return self.table["far"] if x > 150.0 else self.table["centre"]

    def caption(self, target_id: str, objects: Mapping[str, TableObject]) -> str:
        """The sentence for a target id (object id, ``robot``, ``therapist``, an area, elsewhere)."""
        if target_id == ELSEWHERE:
            return self.table["elsewhere"]
        obj = objects.get(target_id)
        if obj is None:
            return self.table.get(target_id, target_id)
        if obj.kind in ("robot", "therapist"):
            return self.table[obj.kind]
        if obj.kind == "area":
            return self.table["area"].format(label=obj.label, where="")
        return self.table["object"].format(label=obj.label, where=self.where(obj)).strip()



@dataclass(slots=True)
class _Run:
    target: str
    start_ns: int
    last_ns: int
    probs: list[float] = field(default_factory=list)


class EpisodeTracker:
    """Turns AttentionEstimates, cues and markers into Episodes; ``confirm`` gets confirmed targets."""

    def __init__(self, *, min_dwell_s: float = 0.2, min_look_away_s: float = 0.5, enter_p: float = 0.5,
                 exit_p: float = 0.3, window_s: float = 5.0, reward_window_s: float = 2.0, max_gap_s: float = 0.5,
                 templates: CaptionTemplates | None = None,
                 confirm: Callable[[str], None] | None = None) -> None:
        self.min_dwell_ns = int(min_dwell_s * 1e9)
        self.min_look_away_ns = int(min_look_away_s * 1e9)
        self.enter_p, self.exit_p = enter_p, exit_p
        self.window_ns = int(window_s * 1e9)
        self.reward_window_ns = int(reward_window_s * 1e9)
        self.max_gap_ns = int(max_gap_s * 1e9)
        self.templates = templates or CaptionTemplates()
        self.confirm = confirm
        self._cur: _Run | None = None
        self._pending: _Run | None = None
        self._cues: list[Cue] = []
        self._last_fix: tuple[str, int] | None = None  # (target, end_ns) of the last closed fixation

    def _kind(self, target: str) -> str:
        if target == ELSEWHERE:
            return "look_away"
        return "eye_contact" if target in EYE_CONTACT_TARGETS else "fixation"

    def _close(self, run: _Run, end_ns: int, objects: Mapping[str, TableObject]) -> list[Episode]:
        dur = end_ns - run.start_ns
        kind = self._kind(run.target)
        need = self.min_look_away_ns if kind == "look_away" else self.min_dwell_ns
        if dur < need:
            return []
        mean_p = sum(run.probs) / len(run.probs) if run.probs else 0.0
        cap = self.templates.caption(run.target, objects)
        if kind != "look_away":
            self._last_fix = (run.target, end_ns)
        return [Episode(kind, run.target, run.start_ns, end_ns, dur / 1e9, mean_p, caption=cap)]

    def _fixation_started(self, target: str, start_ns: int, objects: Mapping[str, TableObject]) -> list[Episode]:
        """Joint attention: the first fixation on a cued target inside the window succeeds."""
        out = []
        for cue in list(self._cues):
            if cue.target_id == target and cue.t_ns <= start_ns <= cue.t_ns + self.window_ns:
                lat = (start_ns - cue.t_ns) / 1e9
                out.append(Episode("joint_attention", target, cue.t_ns, start_ns, lat, 1.0,
                                   cue_id=cue.cue_id or None, latency_s=lat, success=True,
                                   caption=self.templates.caption(target, objects)))
                self._cues.remove(cue)
                if self.confirm is not None:
                    self.confirm(target)
        return out

    def _expire_cues(self, now_ns: int) -> list[Episode]:
        out = []
        for cue in [c for c in self._cues if now_ns > c.t_ns + self.window_ns]:
            out.append(Episode("joint_attention", cue.target_id, cue.t_ns, cue.t_ns + self.window_ns,
                               self.window_ns / 1e9, 0.0, cue_id=cue.cue_id or None, latency_s=None,
                               success=False))
            self._cues.remove(cue)
        return out

    def on_cue(self, cue: Cue) -> None:
        self._cues.append(cue)

    def on_marker(self, marker: Marker) -> None:
        """A ``reward`` confirms the current fixation, or the one that just ended."""
        if marker.kind != "reward" or self.confirm is None:
            return
        target = marker.target_id
        if target is None and self._cur is not None and self._cur.target != ELSEWHERE \
                and self._cur.last_ns - self._cur.start_ns >= self.min_dwell_ns:
            target = self._cur.target
        if target is None and self._last_fix is not None and marker.t_ns - self._last_fix[1] <= self.reward_window_ns:
            target = self._last_fix[0]
        if target is not None and target != ELSEWHERE:
            self.confirm(target)

    def update(self, est: AttentionEstimate | None, t_ns: int, objects: Mapping[str, TableObject], *,
               valid: bool = True) -> list[Episode]:
        """One frame. ``valid=False`` (no usable gaze: face lost, NaN ray) neither extends nor
        switches the current run; a gap longer than ``max_gap_s`` ends it where the data ended."""
        out = self._expire_cues(t_ns)
        if not valid:
            cur = self._cur
            if cur is not None and t_ns - cur.last_ns > self.max_gap_ns:
                out += self._close(cur, cur.last_ns, objects)
                self._cur, self._pending = None, None
            return out
        if est is None:
            est = AttentionEstimate(t_ns, {ELSEWHERE: 1.0}, ELSEWHERE, 0.0)
        cand = est.map_target if est.map_probability >= self.enter_p else None
        cur = self._cur
        if cur is None:
            self._cur = _Run(cand or ELSEWHERE, t_ns, t_ns, [est.map_probability])
            if self._cur.target != ELSEWHERE:
                out += self._fixation_started(self._cur.target, t_ns, objects)
            return out
        if cand is None:  # nobody above enter_p: hold the current target while it stays >= exit_p
            cand = cur.target if est.posterior.get(cur.target, 0.0) >= self.exit_p else ELSEWHERE
        if cand == cur.target:
            cur.last_ns = t_ns
            cur.probs.append(est.posterior.get(cur.target, 0.0))
            self._pending = None
            return out
        p = self._pending
        if p is None or p.target != cand:
            self._pending = _Run(cand, t_ns, t_ns, [est.posterior.get(cand, 0.0)])
            return out
        p.last_ns = t_ns
        p.probs.append(est.posterior.get(cand, 0.0))
        if t_ns - p.start_ns >= self.min_dwell_ns:  # the new target has held: switch
            out += self._close(cur, p.start_ns, objects)
            self._cur, self._pending = p, None
            if self._kind(p.target) != "look_away":
                out += self._fixation_started(p.target, p.start_ns, objects)
        return out

    def flush(self, t_ns: int, objects: Mapping[str, TableObject]) -> list[Episode]:
        """Close what is open (end of session)."""
        out = []
        if self._cur is not None:
            out += self._close(self._cur, t_ns, objects)
            self._cur = None
        return out + self._expire_cues(t_ns + self.window_ns + 1)
