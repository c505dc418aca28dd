"""One stored session in columns: what reports, exports and the dashboard's replay read.

Columns are numpy arrays so the summaries (dwell per target, tracked share per camera) are
vectorised; episodes, markers and cues stay lists of wire dicts (there are few of them).
"""

from __future__ import annotations

import csv
import io
import json
import logging
from dataclasses import dataclass, field
from typing import Any

import numpy as np

logger = logging.getLogger(__name__)

# A gap longer than this between two frames is missing data, not dwell.
MAX_FRAME_GAP_S = 0.25


@dataclass(slots=True)
class SessionData:
    """Everything about one session that a report needs."""

    session: dict[str, Any]
    gaze_t_ns: np.ndarray = field(default_factory=lambda: np.zeros(0, np.int64))
    gaze_origin_mm: np.ndarray = field(default_factory=lambda: np.zeros((0, 3)))
    gaze_direction: np.ndarray = field(default_factory=lambda: np.zeros((0, 3)))
    gaze_confidence: np.ndarray = field(default_factory=lambda: np.zeros(0))
    gaze_sensor: np.ndarray = field(default_factory=lambda: np.zeros(0, dtype=object))
    gaze_source: np.ndarray = field(default_factory=lambda: np.zeros(0, dtype=object))
    att_t_ns: np.ndarray = field(default_factory=lambda: np.zeros(0, np.int64))
    att_target: np.ndarray = field(default_factory=lambda: np.zeros(0, dtype=object))
    att_probability: np.ndarray = field(default_factory=lambda: np.zeros(0))
    # a decision made on a usable gaze; without one (face lost, blink) the frame is missing data
    att_valid: np.ndarray = field(default_factory=lambda: np.zeros(0, bool))
    episodes: list[dict[str, Any]] = field(default_factory=list)
    markers: list[dict[str, Any]] = field(default_factory=list)
    cues: list[dict[str, Any]] = field(default_factory=list)
    labels: dict[str, str] = field(default_factory=dict)
    corrections: list[dict[str, Any]] = field(default_factory=list)
    notes: list[dict[str, Any]] = field(default_factory=list)
    calibration: dict[str, Any] = field(default_factory=dict)

    @property
    def session_id(self) -> int:
        return int(self.session.get("session_id", -1))

    def t0_ns(self) -> int:
        starts = [a[0] for a in (self.gaze_t_ns, self.att_t_ns) if a.size]
        return int(min(starts)) if starts else int(self.session.get("start_ns") or 0)

    def duration_s(self) -> float:
        ends = [a[-1] for a in (self.gaze_t_ns, self.att_t_ns) if a.size]
        return max(0.0, (int(max(ends)) - self.t0_ns()) / 1e9) if ends else 0.0

    def label(self, target: str) -> str:
        return self.labels.get(target, target)

    def valid(self) -> np.ndarray:
        """Which attention rows rest on a usable gaze (all, when the column was not loaded)."""
        return self.att_valid if self.att_valid.size == self.att_t_ns.size else np.ones(self.att_t_ns.size, bool)

    def dwell_s(self) -> dict[str, float]:
        """Seconds the MAP target was each target (frame durations, gaps capped; frames without
        a usable gaze count for nothing: missing data, not looking elsewhere)."""
        if self.att_t_ns.size < 2:
            return {}
        dt = np.diff(self.att_t_ns).astype(float) / 1e9
        dt = np.append(dt, np.median(dt))
        dt[dt > MAX_FRAME_GAP_S] = 0.0
        dt[~self.valid()] = 0.0
        targets, inv = np.unique(self.att_target.astype(str), return_inverse=True)
        sums = np.bincount(inv, weights=dt, minlength=targets.size)
        return {str(t): float(s) for t, s in zip(targets, sums)}

    def tracked_share(self) -> dict[str, float]:
        """Share of frames in which each camera tracked the face (``none`` = no camera did)."""
        n = self.gaze_t_ns.size
        if n == 0:
            return {}
        tracked = np.isin(self.gaze_source.astype(str), ("face", "blink"))
        sensors = np.where(tracked, self.gaze_sensor.astype(str), "none")
        names, counts = np.unique(sensors, return_counts=True)
        return {str(k): float(c) / n for k, c in zip(names, counts)}

    def episodes_of(self, kind: str) -> list[dict[str, Any]]:
        return [e for e in self.episodes if e.get("kind") == kind]

    def to_csv(self) -> str:
        """One row per gaze sample, with the attention decision nearest in time."""
        buf = io.StringIO()
        w = csv.writer(buf)
        w.writerow(["t_ns", "ox_mm", "oy_mm", "oz_mm", "dx", "dy", "dz", "confidence", "sensor_id", "source",
                    "map_target", "map_label", "map_probability"])
        target, prob = self._attention_at(self.gaze_t_ns)
        for i in range(self.gaze_t_ns.size):  # export, not per frame: a plain loop over rows is fine
            o, d = self.gaze_origin_mm[i], self.gaze_direction[i]
            w.writerow([int(self.gaze_t_ns[i]), *(f"{x:.2f}" for x in o), *(f"{x:.5f}" for x in d),
                        f"{self.gaze_confidence[i]:.3f}", self.gaze_sensor[i], self.gaze_source[i],
                        target[i], self.label(str(target[i])) if target[i] else "", f"{prob[i]:.3f}"])
        return buf.getvalue()

    def to_json(self) -> str:
        return json.dumps({
            "session": self.session,
            "gaze": {"t_ns": self.gaze_t_ns.tolist(), "origin_mm": self.gaze_origin_mm.tolist(),
                     "direction": self.gaze_direction.tolist(), "confidence": self.gaze_confidence.tolist(),
                     "sensor_id": self.gaze_sensor.tolist(), "source": self.gaze_source.tolist()},
            "attention": {"t_ns": self.att_t_ns.tolist(), "map_target": self.att_target.tolist(),
                          "map_probability": self.att_probability.tolist()},
            "episodes": self.episodes, "markers": self.markers, "cues": self.cues, "labels": self.labels,
            "corrections": self.corrections, "notes": self.notes, "calibration": self.calibration,
        })

    def _attention_at(self, t_ns: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        if self.att_t_ns.size == 0:
            return np.full(t_ns.size, "", dtype=object), np.zeros(t_ns.size)
        idx = np.clip(np.searchsorted(self.att_t_ns, t_ns, side="right") - 1, 0, self.att_t_ns.size - 1)
        return self.att_target[idx], self.att_probability[idx]
