"""Supervised autonomy: a therapist corrects a decision of the system, live or afterwards.

A correction says the decision at a moment was ``wrong``, or that the child ``was`` looking at
another target. It is stored with its time, the user and what the system had decided, in the
order corrections arrive (two therapists at once: both kept). One naming a table object is
also a confirmed fixation: :class:`Confirmation` carries that object's appearance and the rest
of the table to the child's learned prior (seed 001) through the running service's hook.
"""

from __future__ import annotations

import logging
import time
from dataclasses import dataclass, field
from typing import Any, Literal

from gazetable.core.types import ELSEWHERE
from gazetable.web.storeview import StoreView

logger = logging.getLogger(__name__)

Kind = Literal["wrong", "was"]


class CorrectionError(ValueError):
    """A refused correction; ``status`` is the HTTP answer, the message names the field."""

    def __init__(self, message: str, *, status: int = 422) -> None:
        super().__init__(message)
        self.status = status


@dataclass(frozen=True, slots=True)
class Confirmation:
    """A fixation the therapist confirmed: the object's appearance and the others on the table."""

    child_code: str | None
    object_id: str
    mean_uv: tuple[float, float]
    size_mm: float
    others: list[tuple[tuple[float, float], float]] = field(default_factory=list)


def _objects(view: StoreView, session_id: int, live_objects: list[dict[str, Any]] | None) -> dict[str, dict[str, Any]]:
    """The session's targets by id: what is on the table now (live), else what the store kept."""
    out = {o.object_id: o.to_dict() for o in view.store.objects(session_id)}
    for o in live_objects or []:
        out[str(o["object_id"])] = dict(o)
    return out


def session_window_ns(view: StoreView, session_id: int) -> tuple[int, int, int]:
    """(first, last, t0) ns a correction may name: the session's span, its data's span included;
    t0 is where the report's time axis starts (its first stored row)."""
    row = view.store.session(session_id)
    assert row is not None
    stored = view.store.time_range(session_id)
    start = int(row.get("start_ns") or 0)
    end = time.monotonic_ns() if row.get("state") == "running" else int(row.get("end_ns") or start)
    lo, hi = (start, end) if stored is None else (min(start, stored[0]), max(end, stored[1]))
    return lo, hi, stored[0] if stored is not None else start


def correct(view: StoreView, session_id: int, *, user: str, kind: str, target: str | None = None,
            t_ns: int | None = None, t_s: float | None = None, live: bool = False, note: str = "",
            system_target: str | None = None, live_objects: list[dict[str, Any]] | None = None,
            rig_targets: tuple[str, ...] = ("robot", "therapist")) -> tuple[dict[str, Any], Confirmation | None]:
    """Check and store one correction; returns its row and, for an object, the confirmation.

    The moment is ``t_ns`` (the session's clock), or ``t_s`` seconds from the session's first
    stored row, or now (a running session only). ``system_target`` is what the system decided
    then (default: the stored decision at that moment).
    """
    row = view.session(session_id)  # StoreViewError (404) for an unknown session
    if kind not in ("wrong", "was"):
        raise CorrectionError(f"kind: {kind!r} is not 'wrong' or 'was'")
    lo, hi, t0 = session_window_ns(view, session_id)
    if t_ns is None and t_s is not None:
        t_ns = t0 + int(round(float(t_s) * 1e9))
    if t_ns is None:
        if row["state"] != "running":
            raise CorrectionError(f"t_s: session {session_id} has ended; say when (seconds into the session)")
        t_ns = time.monotonic_ns()  # now: inside the running session by definition
    elif not lo <= t_ns <= hi:
        raise CorrectionError(f"t_s: {(t_ns - t0) / 1e9:.1f} s is outside session {session_id} "
                              f"({(lo - t0) / 1e9:.1f} to {(hi - t0) / 1e9:.1f} s)")
    objects = _objects(view, session_id, live_objects)
    known = sorted({*objects, *rig_targets, ELSEWHERE})
    if kind == "was":
        if not target:
            raise CorrectionError("target: 'was' needs the target the child looked at")
        if target not in known:
            raise CorrectionError(f"target: {target!r} is not a target of session {session_id} (known: {known})")
    else:
        target = None
    said = system_target if system_target is not None else (view.store.attention_at(session_id, t_ns) or ELSEWHERE)
    if kind == "was" and target == said:
        raise CorrectionError(f"target: the system already said {target!r} then; nothing to correct", status=409)
    cid = view.store.add_correction(session_id, t_ns=t_ns, user=user, kind=kind, system_target=said,  # type: ignore[arg-type]
                                    target=target, live=live, note=note)
    logger.info("session %d: correction %d by %s at %.1f s: system said %s, %s", session_id, cid, user,
                (t_ns - t0) / 1e9, said, "wrong" if kind == "wrong" else f"was {target}")
    stored = {"id": cid, "session_id": session_id, "t_ns": t_ns, "t_s": (t_ns - t0) / 1e9, "user": user,
              "kind": kind, "system_target": said, "target": target, "live": live, "note": note}
    confirm = None
    obj = objects.get(target or "")
    if obj is not None and obj.get("kind", "object") == "object":
        others = [(tuple(o["mean_uv"]), float(o["size_mm"])) for oid, o in objects.items()
                  if oid != target and o.get("kind", "object") == "object"]
        confirm = Confirmation(row.get("child_code"), str(target), tuple(obj["mean_uv"]),  # type: ignore[arg-type]
                               float(obj["size_mm"]), others)  # type: ignore[arg-type]
    return stored, confirm
