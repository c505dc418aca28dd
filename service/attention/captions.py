"""Captions: a short sentence per fixation ("the red ball on your left"), seed 000's point.

Sentences come from a template table that another language can replace: a mapping of keys to
format strings, loadable from a JSON file. Side words are from the child's point of view (the
table frame's +y is the child's left).
"""

from __future__ import annotations

import json
import logging
import string
from pathlib import Path
from typing import Mapping

from gazetable.core.types import ELSEWHERE, TableObject

logger = logging.getLogger(__name__)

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
