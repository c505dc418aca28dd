"""Target colours safe for colour-blind readers (Okabe & Ito 2008), shared by the dashboard, the
report, the web pages and the plots, so a target has one colour everywhere.

The robot and the therapist have fixed colours; "elsewhere" is grey; table objects take the
remaining colours in the natural order of their ids (``obj2`` before ``obj10``), which for the
tracker's ids is the order they appeared in, so the live view and a later report agree.
"""

from __future__ import annotations

import re
import threading
from collections.abc import Iterable

from gazetable.core.types import ELSEWHERE

OKABE_ITO = {"orange": "#E69F00", "sky_blue": "#56B4E9", "bluish_green": "#009E73", "yellow": "#F0E442",
             "blue": "#0072B2", "vermillion": "#D55E00", "reddish_purple": "#CC79A7", "black": "#000000"}
FIXED = {"robot": OKABE_ITO["blue"], "therapist": OKABE_ITO["vermillion"], ELSEWHERE: "#999999"}
OBJECT_COLOURS = tuple(OKABE_ITO[k] for k in ("orange", "sky_blue", "bluish_green", "reddish_purple", "yellow"))
UNKNOWN = "#777777"


def natural_key(target_id: str) -> tuple:
    """``obj2`` < ``obj10``: digit runs compare as numbers."""
    return tuple(int(p) if p.isdigit() else p for p in re.split(r"(\d+)", target_id))


def target_colours(target_ids: Iterable[str]) -> dict[str, str]:
    """A hex colour per target id: fixed ones for robot / therapist / elsewhere, objects in turn."""
    out: dict[str, str] = {}
    objects = sorted({t for t in target_ids if t not in FIXED}, key=natural_key)
    for i, t in enumerate(objects):
        out[t] = OBJECT_COLOURS[i % len(OBJECT_COLOURS)]
    out.update({t: c for t, c in FIXED.items()})
    return out


def rgb(hex_colour: str) -> tuple[int, int, int]:
    h = hex_colour.lstrip("#")
    return int(h[0:2], 16), int(h[2:4], 16), int(h[4:6], 16)


def text_colour(hex_colour: str) -> str:
    """Black or white, whichever reads better on ``hex_colour`` (relative luminance)."""
    r, g, b = (c / 255.0 for c in rgb(hex_colour))
    return "#000000" if 0.2126 * r + 0.7152 * g + 0.0722 * b > 0.45 else "#FFFFFF"


class ColourBook:
    """The targets seen so far and their colours: one per dashboard, shared by its 3D scene and
    its live panel so a target has the same colour in both (thread-safe)."""

    def __init__(self, target_ids: Iterable[str] = ()) -> None:
        self._lock = threading.Lock()
        self._seen: set[str] = set(target_ids)
        self._colours = target_colours(self._seen)

    def add(self, target_ids: Iterable[str]) -> dict[str, str]:
        """Note these targets; returns every colour."""
        with self._lock:
            new = set(target_ids) - self._seen
            if new:
                self._seen |= new
                self._colours = target_colours(self._seen)
            return self._colours

    def colours(self) -> dict[str, str]:
        with self._lock:
            return self._colours

    def seen(self) -> set[str]:
        with self._lock:
            return set(self._seen)
