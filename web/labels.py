"""The checks of a therapist's rename of an object (one source of truth: the tracker's labels).

A label is trimmed, must not be empty or longer than :data:`MAX_LABEL_LEN`, must not hold
control characters or angle brackets, and must be unique on the table (another object already
called that would make the report, the dashboard and the robot's prompts ambiguous).
"""

from __future__ import annotations

from collections.abc import Iterable, Mapping
from typing import Any

MAX_LABEL_LEN = 64


class LabelError(ValueError):
    """A refused rename; ``status`` is the HTTP answer (422 bad label, 409 taken)."""

    def __init__(self, message: str, *, status: int = 422) -> None:
        super().__init__(message)
        self.status = status


def check_label(label: str, *, object_id: str, objects: Iterable[Mapping[str, Any]]) -> str:
    """The cleaned label for ``object_id``, or :class:`LabelError` saying why not."""
    clean = label.strip()
    if not clean:
        raise LabelError(f"label: empty (object {object_id!r} keeps its label)")
    if len(clean) > MAX_LABEL_LEN:
        raise LabelError(f"label: {len(clean)} characters, at most {MAX_LABEL_LEN} (object {object_id!r})")
    if any(ord(c) < 32 or c in "<>" for c in clean):
        raise LabelError("label: no control characters or '<' '>'")
    for o in objects:
        other = str(o.get("object_id"))
        if other != object_id and str(o.get("label", "")).strip().casefold() == clean.casefold():
            raise LabelError(f"label: {clean!r} is already object {other}'s; labels are unique on the table",
                             status=409)
    return clean
