"""The attention indices of a session, as therapists read them (Santos et al. 2024's indices).

Share of time on the robot, the therapist, the objects and elsewhere (of the time with an
attention decision); eye contact as bouts per minute and their mean duration; joint attention
as the share of cues followed and the mean latency of those followed; the therapist's
corrections. Computed from the session's columns (:class:`SessionData`); stored with the
summary at the end of a session, so the child's page reads many sessions cheaply.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass, field
from typing import Any

from gazetable.core.types import ELSEWHERE
from gazetable.web.sessiondata import SessionData

SHARE_GROUPS = ("robot", "therapist", "objects", "elsewhere")
FACE_TARGETS = ("robot", "therapist")


@dataclass(slots=True)
class Indices:
    """One session's indices; ``None`` where the session has nothing to measure it on."""

    session_id: int
    duration_s: float
    has_data: bool
    share: dict[str, float] = field(default_factory=dict)  # SHARE_GROUPS -> fraction of decided time
    eye_contact_bouts: int = 0
    eye_contact_s: float = 0.0
    eye_contact_per_min: float | None = None
    eye_contact_mean_s: float | None = None
    ja_cues: int = 0
    ja_followed: int = 0
    ja_success_rate: float | None = None
    ja_latency_s: float | None = None
    looks: dict[str, int] = field(default_factory=dict)  # fixations per target id
    corrections: int = 0

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)

    @staticmethod
    def from_dict(d: dict[str, Any]) -> "Indices":
        known = {k: d[k] for k in Indices.__dataclass_fields__ if k in d}
        return Indices(**known)


def group_of(target: str) -> str:
    """Which share a target counts toward."""
    if target in FACE_TARGETS:
        return target
    return "elsewhere" if target in (ELSEWHERE, "") else "objects"


def session_indices(data: SessionData) -> Indices:
    """Every index of one session (no data: ``has_data`` False and the rates ``None``)."""
    dwell = data.dwell_s()
    total = sum(dwell.values())
    out = Indices(session_id=data.session_id, duration_s=data.duration_s(), has_data=total > 0,
                  corrections=len(data.corrections))
    if total > 0:
        out.share = {g: 0.0 for g in SHARE_GROUPS}
        for target, s in dwell.items():
            out.share[group_of(target)] += s / total
    eye = data.episodes_of("eye_contact")
    out.eye_contact_bouts = len(eye)
    out.eye_contact_s = float(sum(float(e.get("duration_s") or 0.0) for e in eye))
    minutes = out.duration_s / 60.0
    if out.has_data and minutes > 0:
        out.eye_contact_per_min = out.eye_contact_bouts / minutes
    if eye:
        out.eye_contact_mean_s = out.eye_contact_s / len(eye)
    ja = data.episodes_of("joint_attention")
    out.ja_cues = max(len(data.cues), len(ja))
    followed = [e for e in ja if e.get("success")]
    out.ja_followed = len(followed)
    if out.ja_cues:
        out.ja_success_rate = out.ja_followed / out.ja_cues
    lat = [float(e["latency_s"]) for e in followed if e.get("latency_s") is not None]
    if lat:
        out.ja_latency_s = sum(lat) / len(lat)
    for e in data.episodes_of("fixation"):
        t = str(e.get("target", ""))
        out.looks[t] = out.looks.get(t, 0) + 1
    return out


def fmt(value: float | None, spec: str = ".2f", *, percent: bool = False) -> str:
    """A value for a table cell ("-" when undefined)."""
    if value is None or (isinstance(value, float) and not math.isfinite(value)):
        return "-"
    return f"{100 * value:.0f} %" if percent else format(value, spec)
