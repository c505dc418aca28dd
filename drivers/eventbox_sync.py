"""Per-camera latency offsets from the event box's LED flash seen in the colour streams.

Each camera stamps a frame with host time ``t_ns``, which lags the true exposure by an unknown
``L``. The box says when its LED went on (a ``sync_flash`` marker) and for how long. A camera
first sees the flash on the first frame exposed after the onset (stamped ``onset + L + U``,
``U`` uniform in one frame period) and last sees it on the last frame exposed before the end
(``end + L - U'``). The mean of those two edges cancels the frame-phase bias, so over a few
flashes it estimates ``L`` without knowing the frame rate.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass, field
from typing import Mapping, Sequence

import cv2
import numpy as np

from gazetable.core.types import Frame, Marker

logger = logging.getLogger(__name__)


@dataclass(frozen=True, slots=True)
class LatencyOffset:
    """One camera's estimated lag of its frame stamps behind the true exposure."""

    sensor_id: str
    offset_ns: int
    spread_ns: int
    flashes_used: int


@dataclass(slots=True)
class _Series:
    t_ns: list[int] = field(default_factory=list)
    score: list[float] = field(default_factory=list)
    background: np.ndarray | None = None
    lit_run: int = 0


class FlashDetector:
    """Scores each colour frame for "a small region got much brighter than usual".

    Frames are shrunk by ``downscale`` and blurred, so one score is a few vectorised OpenCV
    calls; the background is a slow running mean that a short flash barely moves.
    ``roi_px`` (x, y, w, h) restricts the search to where the LED is, if known.
    """

    def __init__(self, *, roi_px: tuple[int, int, int, int] | None = None, downscale: int = 4,
                 min_rise: float = 40.0, background_alpha: float = 0.05,
                 max_lit_frames: int = 30) -> None:
        if downscale < 1:
            raise ValueError(f"FlashDetector.downscale must be >= 1, got {downscale}")
        self.roi_px = roi_px
        self.downscale = downscale
        self.min_rise = min_rise
        self.alpha = background_alpha
        self.max_lit_frames = max_lit_frames
        self._series: dict[str, _Series] = {}

    def push(self, frame: Frame) -> float:
        """Score one frame (and learn its background); returns the score."""
        img = frame.image
        if not isinstance(img, np.ndarray) or img.ndim != 3 or img.shape[2] != 3:
            raise ValueError(f"FlashDetector: sensor {frame.sensor_id} frame {frame.seq} is not "
                             f"a BGR image (shape {getattr(img, 'shape', None)})")
        if self.roi_px is not None:
            x, y, w, h = self.roi_px
            img = img[y:y + h, x:x + w]
        gray = cv2.GaussianBlur(_gray_small(img, self.downscale), (3, 3), 0)
        s = self._series.setdefault(frame.sensor_id, _Series())
        if s.background is None:
            s.background = gray.copy()
        rise = gray - s.background
        score = float(rise.max())
        # Learn everything but the lit pixels, so slow scene changes fade and the flash does not.
        quiet = (rise < self.min_rise).astype(np.uint8)
        cv2.accumulateWeighted(gray, s.background, self.alpha, mask=quiet)
        s.lit_run = s.lit_run + 1 if score >= self.min_rise else 0
        if s.lit_run > self.max_lit_frames:  # lit far longer than a flash: the scene changed
            s.background = gray.copy()
            s.lit_run = 0
        s.t_ns.append(frame.t_ns)
        s.score.append(score)
        return score

    def intervals(self, sensor_id: str) -> list[tuple[int, int]]:
        """(first lit frame t_ns, last lit frame t_ns) of each lit run of ``sensor_id``."""
        s = self._series.get(sensor_id)
        if s is None:
            raise KeyError(f"FlashDetector: no frames from sensor {sensor_id!r}")
        t = np.asarray(s.t_ns, np.int64)
        lit = np.asarray(s.score) >= self.min_rise
        edges = np.diff(np.concatenate([[0], lit.astype(np.int8), [0]]))
        starts = np.flatnonzero(edges == 1)
        ends = np.flatnonzero(edges == -1) - 1
        return [(int(t[a]), int(t[b])) for a, b in zip(starts, ends)]

    def sensors(self) -> list[str]:
        return sorted(self._series)


def _gray_small(image: np.ndarray, downscale: int) -> np.ndarray:
    small = cv2.resize(image, None, fx=1 / downscale, fy=1 / downscale,
                       interpolation=cv2.INTER_AREA) if downscale > 1 else image
    return small.max(axis=2).astype(np.float32)


def locate_led(frames: Sequence[Frame], flashes: Sequence[Marker], *, downscale: int = 2,
               max_lag_ns: int = 500_000_000, box_px: int = 48) -> tuple[int, int, int, int]:
    """Where the LED is in one camera's frames: an ROI (x, y, w, h) in full-resolution pixels.

    Per flash, each pixel's brightest value in the flash's window (onset to end + ``max_lag_ns``)
    minus its mean over the gap before the flash; the LED is the spot that rose in every flash
    (where the smallest rise over the flashes is largest), while a moving person brightens a spot
    in some flashes and not in others. Needs frames of a few flashes and of the gaps before them.
    """
    marks = sorted((m for m in flashes if m.kind == "sync_flash"), key=lambda m: m.t_ns)
    if not frames or not marks:
        raise ValueError("locate_led: needs frames and sync_flash markers")
    sensor = frames[0].sensor_id
    on = np.array([m.t_ns for m in marks], np.int64)
    end = on + np.array([flash_duration_ns(m) for m in marks], np.int64) + max_lag_ns
    end = np.minimum(end, np.append(on[1:], np.iinfo(np.int64).max))  # windows must not overlap
    peak: dict[int, np.ndarray] = {}
    base: dict[int, list] = {}  # flash -> [sum, count] of the gap before it
    for f in frames:  # per frame; the image maths is vectorised
        k = int(np.searchsorted(on, f.t_ns, side="right")) - 1
        g = _gray_small(f.image, downscale)
        if k >= 0 and f.t_ns <= end[k]:
            peak[k] = g if k not in peak else np.maximum(peak[k], g)
        elif k + 1 < len(on):  # in the gap before flash k + 1
            acc = base.setdefault(k + 1, [np.zeros_like(g), 0])
            acc[0] += g
            acc[1] += 1
    rises = [peak[k] - base[k][0] / base[k][1] for k in sorted(peak) if k in base]
    if not rises:
        raise ValueError(f"locate_led: sensor {sensor} frames do not span flashes and the gaps before them")
    rise = np.min(rises, axis=0)
    y, x = np.unravel_index(int(np.argmax(rise)), rise.shape)
    h_img, w_img = frames[0].image.shape[:2]
    cx, cy = int(x * downscale + downscale // 2), int(y * downscale + downscale // 2)
    x0, y0 = max(0, cx - box_px // 2), max(0, cy - box_px // 2)
    logger.info("sync flash: sensor %s LED near (%s, %s) px (rose %.0f in each of %d flashes)", sensor, cx, cy,
                float(rise[y, x]), len(rises))
    return (x0, y0, min(box_px, w_img - x0), min(box_px, h_img - y0))


def measure_latency(frames: Sequence[Frame], flashes: Sequence[Marker], *,
                    max_lag_ns: int = 500_000_000, min_rise: float = 40.0
                    ) -> dict[str, LatencyOffset]:
    """Every camera's latency from frames recorded while the box flashed: locate the LED per
    camera, then match its lit runs to the flashes (:func:`latency_offsets`)."""
    by_sensor: dict[str, list[Frame]] = {}
    for f in frames:
        by_sensor.setdefault(f.sensor_id, []).append(f)
    out: dict[str, LatencyOffset] = {}
    for sensor_id, fs in by_sensor.items():
        fs.sort(key=lambda f: f.t_ns)
        roi = locate_led(fs, flashes, max_lag_ns=max_lag_ns)
        det = FlashDetector(roi_px=roi, downscale=1, min_rise=min_rise)
        for f in fs:
            det.push(f)
        out.update(latency_offsets(flashes, det, max_lag_ns=max_lag_ns))
    return out


def flash_duration_ns(marker: Marker) -> int:
    """The LED on-time from a ``sync_flash`` marker's note (``dur_ms=<n>``)."""
    for part in marker.note.split():
        if part.startswith("dur_ms="):
            return int(part.removeprefix("dur_ms=")) * 1_000_000
    raise ValueError(f"sync_flash marker at {marker.t_ns} has no dur_ms in note {marker.note!r}")


def latency_offsets(flashes: Sequence[Marker], detector: FlashDetector, *,
                    max_lag_ns: int = 500_000_000) -> dict[str, LatencyOffset]:
    """Match every camera's lit runs to the flashes and estimate each camera's lag.

    A run matches the flash whose onset precedes it by at most ``max_lag_ns``; flashes a
    camera missed (or extra bright runs) are skipped. Cameras with no matched flash are absent.
    """
    marks = sorted((m for m in flashes if m.kind == "sync_flash"), key=lambda m: m.t_ns)
    if not marks:
        raise ValueError("latency_offsets: no sync_flash markers given")
    on = np.array([m.t_ns for m in marks], np.int64)
    off = on + np.array([flash_duration_ns(m) for m in marks], np.int64)
    out: dict[str, LatencyOffset] = {}
    for sensor_id in detector.sensors():  # a handful of cameras, each vectorised below
        runs = np.array(detector.intervals(sensor_id), np.int64).reshape(-1, 2)
        if runs.size == 0:
            logger.warning("sync flash: sensor %s never saw the LED", sensor_id)
            continue
        idx = np.searchsorted(on, runs[:, 0], side="right") - 1
        ok = (idx >= 0)
        idx_c = np.clip(idx, 0, None)
        lag_on = runs[:, 0] - on[idx_c]
        ok &= (lag_on >= 0) & (lag_on <= max_lag_ns)
        if not ok.any():
            logger.warning("sync flash: sensor %s saw no run within %s ms of a flash",
                           sensor_id, max_lag_ns / 1e6)
            continue
        lag_off = runs[:, 1] - off[idx_c]
        ok &= lag_off <= max_lag_ns  # a run much longer than the flash is something else
        if not ok.any():
            continue
        est = (lag_on[ok] + lag_off[ok]) / 2.0
        out[sensor_id] = LatencyOffset(sensor_id, int(np.median(est)),
                                       int(np.std(est)), int(ok.sum()))
    return out


def apply_offsets(stamps_ns: Mapping[str, int], offsets: Mapping[str, LatencyOffset]) -> dict[str, int]:
    """Frame stamps corrected to true exposure time (stamp minus the camera's lag)."""
    return {k: t - (offsets[k].offset_ns if k in offsets else 0) for k, t in stamps_ns.items()}
