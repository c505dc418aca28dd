"""The event box's clock on the host's: offset, drift and command delays, estimated from pings.

The box stamps a command with its own millisecond counter when it reads it (``$HB,<box_ms>``
answers ``$PING``, ``$LED,<box_ms>,...`` answers ``$FLASH``) and its reply leaves later (UART,
USB polling, firmware). So each exchange bounds ``host - box`` of its stamp from below by the
send time (``low``) and from above by the arrival (``high``); the quickest commands bring their
``low`` closest to the truth. The quickest 30 % of the exchanges by round trip (a busy host
delays some by tens of milliseconds) are cut into consecutive groups by box time; the
second-highest ``low`` of each group (robust to a heartbeat that crossed a ping) is a point on
the upper envelope, and a straight line through those points gives the rate (drift) and the
offset. A stamp is its counter truncated to the millisecond, so the envelope lies up to a
millisecond above the offset of a stamp's start: the fit maps a stamp to the middle of its
millisecond, half a millisecond below the envelope, and never past the arrival-side bound. The
spread of the bounds below the envelope and the round trips say how far to trust it. Offset,
rate and delays are all measured, none assumed.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass
from typing import Sequence

import numpy as np

logger = logging.getLogger(__name__)

MIN_PINGS = 5


class BoxClockError(ValueError):
    """Too few or inconsistent ping replies to map the box's clock."""


@dataclass(frozen=True, slots=True)
class PingSample:
    """One ping: host send time, host arrival time of the reply (ns) and the box's stamp (ms)."""

    sent_ns: int
    received_ns: int
    box_ms: int


@dataclass(frozen=True, slots=True)
class BoxClockFit:
    """``host_ns(box_ms)`` for the box's stamps, with what the fit says about its quality."""

    offset_ns: float  # host - box at box_mid_ns
    drift_ppm: float
    box_mid_ns: float
    jitter_ns: float  # spread of the command delays (the send-side bounds below the envelope)
    rtt_p50_ns: float
    rtt_p95_ns: float
    pings_used: int  # the quick ones the fit rests on

    def host_ns(self, box_ms: int) -> int:
        b = box_ms * 1_000_000
        return int(round(b + self.offset_ns + self.drift_ppm * 1e-6 * (b - self.box_mid_ns)))

    def to_dict(self) -> dict[str, float]:
        return {"offset_s": self.offset_ns / 1e9, "drift_ppm": self.drift_ppm,
                "jitter_ms": self.jitter_ns / 1e6, "rtt_p50_ms": self.rtt_p50_ns / 1e6,
                "rtt_p95_ms": self.rtt_p95_ns / 1e6, "pings": self.pings_used}


def fit_box_clock(samples: Sequence[PingSample]) -> BoxClockFit:
    """The box clock from ping replies (at least :data:`MIN_PINGS`); :class:`BoxClockError` otherwise."""
    if len(samples) < MIN_PINGS:
        raise BoxClockError(f"event box: {len(samples)} ping replies, need at least {MIN_PINGS} "
                            "(does the box answer $PING with $HB?)")
    s = np.array([p.sent_ns for p in samples], np.float64)
    r = np.array([p.received_ns for p in samples], np.float64)
    b = np.array([p.box_ms for p in samples], np.float64) * 1e6
    rtt = r - s
    if np.any(rtt < 0):
        raise BoxClockError("event box: a reply arrived before its ping was sent")
    order = np.argsort(b)
    b, s, r = b[order], s[order], r[order]
    low, high = s - b, r - b  # host - box of a stamp's start lies in [low - 1 ms, high]
    quick = np.flatnonzero(r - s <= np.percentile(r - s, 30))
    if len(quick) < MIN_PINGS:
        quick = np.arange(len(b))
    groups = np.array_split(quick, max(2, min(8, len(quick) // 5)))
    env_b = np.array([b[g].mean() for g in groups])
    env = np.array([np.sort(low[g])[-2] if len(g) > 2 else low[g].max() for g in groups])
    b_mid = float(env_b.mean())
    slope, icpt = np.polyfit(env_b - b_mid, env, 1) if np.ptp(env_b) > 0 else (0.0, float(env.mean()))
    if abs(slope) > 0.01:
        raise BoxClockError(f"event box: its clock runs {slope * 100:+.2f} % off the host's "
                            "(box restarted during the measurement?)")
    line = icpt + slope * (b - b_mid)
    offset = float(icpt) - 0.5e6 + min(0.0, float(np.min(high - line)) + 1.0e6)
    below = low - line
    return BoxClockFit(offset, float(slope) * 1e6, b_mid, float(np.std(below[below <= 0])),
                       float(np.percentile(rtt, 50)), float(np.percentile(rtt, 95)), len(quick))
