"""A webcam's formats, sizes and rates: ``v4l2-ctl -d NODE --list-formats-ext`` parsed.

v4l2-ctl (Debian v4l-utils) prints one block per pixel format::

    [0]: 'MJPG' (Motion-JPEG, compressed)
        Size: Discrete 1280x720
            Interval: Discrete 0.033s (30.000 fps)

with ``Size: Stepwise WxH - WxH with step s/s`` or ``Size: Continuous WxH - WxH`` for ranges and
``Interval: Stepwise|Continuous Ts - Ts [with step Ts] (min-max fps)`` for rate ranges.
:func:`choose_mode` picks what a face camera should run at.
"""

from __future__ import annotations

import logging
import re
from dataclasses import dataclass

from gazetable.drivers.discovery.udev import Runner, run_tool

logger = logging.getLogger(__name__)

_FORMAT = re.compile(r"^\s*\[\d+\]:\s*'(?P<fourcc>[^']{1,4})'\s*\((?P<desc>[^)]*)\)")
_SIZE = re.compile(r"^\s*Size:\s*(?P<kind>Discrete|Stepwise|Continuous)\s+(?P<w>\d+)x(?P<h>\d+)"
                   r"(?:\s*-\s*(?P<w2>\d+)x(?P<h2>\d+))?")
_RATE = re.compile(r"^\s*Interval:\s*(?P<kind>Discrete|Stepwise|Continuous)\s.*?\((?P<fps>[\d.]+)(?:-(?P<fps2>[\d.]+))?\s*fps\)")


@dataclass(frozen=True, slots=True)
class FrameSize:
    """A size a format offers (a range when ``max_*`` differ) with its frame rates."""

    width: int
    height: int
    max_width: int
    max_height: int
    rates_fps: tuple[float, ...]  # discrete rates, or (lowest, highest) when rate_range
    rate_range: bool = False

    def fits(self, width: int, height: int) -> bool:
        return self.width <= width <= self.max_width and self.height <= height <= self.max_height

    def offers_fps(self, fps: float) -> bool:
        if self.rate_range:
            return self.rates_fps[0] - 0.5 <= fps <= self.rates_fps[-1] + 0.5
        return any(abs(r - fps) <= 0.5 for r in self.rates_fps)

    def best_fps(self) -> float:
        return max(self.rates_fps, default=0.0)


@dataclass(frozen=True, slots=True)
class VideoFormat:
    fourcc: str
    description: str
    sizes: tuple[FrameSize, ...]


def parse_formats(text: str) -> list[VideoFormat]:
    """Every format of a ``--list-formats-ext`` listing (an empty list when it lists none)."""
    formats: list[VideoFormat] = []
    fourcc, desc, sizes = "", "", []  # type: ignore[var-annotated]
    size: dict | None = None

    def close_size() -> None:
        nonlocal size
        if size is not None:
            sizes.append(FrameSize(size["w"], size["h"], size["w2"], size["h2"], tuple(size["rates"]), size["range"]))
            size = None

    def close_format() -> None:
        close_size()
        if fourcc:
            formats.append(VideoFormat(fourcc, desc, tuple(sizes)))

    for line in text.splitlines():
        if m := _FORMAT.match(line):
            close_format()
            fourcc, desc, sizes = m["fourcc"].strip(), m["desc"].strip(), []
        elif (m := _SIZE.match(line)) and fourcc:
            close_size()
            w, h = int(m["w"]), int(m["h"])
            size = {"w": w, "h": h, "w2": int(m["w2"] or w), "h2": int(m["h2"] or h), "rates": [], "range": False}
        elif (m := _RATE.match(line)) and size is not None:
            if m["fps2"] is not None:  # a range: printed as (min-max fps)
                size["rates"], size["range"] = sorted([float(m["fps"]), float(m["fps2"])]), True
            else:
                size["rates"].append(float(m["fps"]))
    close_format()
    return formats


def list_formats(node: str, *, run: Runner = run_tool) -> tuple[list[VideoFormat], str]:
    """(formats, problem) of ``node``; the problem says why there are none (tool missing, node gone)."""
    code, out = run(["v4l2-ctl", "-d", node, "--list-formats-ext"])
    if code == 127:
        return [], "v4l2-ctl not found: formats unknown (apt install v4l-utils)"
    if code != 0:
        said = out.strip().splitlines()[-1] if out.strip() else f"exit {code}"
        why = "no permission (is the user in group video?)" if "ermission denied" in out else \
            "unplugged, or in use by another program?"
        return [], f"cannot list its formats ({said}): {why}"
    return parse_formats(out), ""


@dataclass(frozen=True, slots=True)
class Mode:
    """What a camera is configured to deliver, and why (``note``: empty when it is the wanted mode)."""

    fourcc: str
    width: int
    height: int
    fps: float
    note: str = ""


def choose_mode(formats: list[VideoFormat], *, width: int = 1280, height: int = 720, fps: float = 30.0) -> Mode | None:
    """The face-camera mode: MJPG at the wanted size and rate, else the nearest MJPG size at that
    rate, else (no MJPG: uncompressed over USB 2) the largest YUYV size at that rate."""
    def modes(fourcc: str) -> list[tuple[int, int, FrameSize]]:
        out = []
        for f in formats:
            if f.fourcc == fourcc:
                for s in f.sizes:
                    out.append((width, height, s) if s.fits(width, height) else (s.max_width, s.max_height, s))
        return out

    mjpg = modes("MJPG")
    for w, h, s in mjpg:
        if (w, h) == (width, height) and s.offers_fps(fps):
            return Mode("MJPG", w, h, fps)
    at_rate = [(abs(w * h - width * height), w, h) for w, h, s in mjpg if s.offers_fps(fps)]
    if at_rate:
        _, w, h = min(at_rate)
        return Mode("MJPG", w, h, fps, f"MJPG {width}x{height} at {fps:g} fps not offered: {w}x{h} instead")
    yuyv = sorted(((w * h, w, h) for w, h, s in modes("YUYV") if s.offers_fps(fps)), reverse=True)
    if yuyv:
        _, w, h = yuyv[0]
        best = max((s.best_fps() for w2, h2, s in modes("YUYV") if (w2, h2) == (width, height)), default=0.0)
        return Mode("YUYV", w, h, fps, f"no MJPG: uncompressed YUYV {w}x{h} at {fps:g} fps"
                    + (f" ({width}x{height} only at {best:g} fps)" if best else "") + "; a camera with MJPG is better")
    return None
