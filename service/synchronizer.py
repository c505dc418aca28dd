"""Builds :class:`FrameSet`s from per-sensor frames around a reference time.

Reference times tick at ``period_ns``; each tick snaps onto the reference sensor's frame when
one lies within the tolerance (so the ticks follow that sensor's clock instead of drifting
against it) and carries on at the nominal period when that sensor is missing. For every tick
each sensor contributes its frame nearest to the reference time if it is within
``tolerance_ns`` (default half a period), else it is listed as missing.

A tick is decided as soon as every sensor is settled (a frame at or after it, or one so close
before it that the sensor's next frame would be farther), or once the newest frame of any
sensor is past ``t_ref + tolerance + grace`` (the data clock: a host running uniformly late
still gets complete sets), or, when nothing arrives at all, once the host clock is
``host_slack`` past that (not for a source paced by its consumer, ``host_clock = False``: its
stamps run behind the host clock and its pauses are no stall). Ticks that can no longer
be served (every buffered frame is past them: a consumer that fell behind or a total outage)
are skipped and counted as dropped; :meth:`Synchronizer.next_latest` hands a consumer that fell
behind the newest FrameSets and counts the older ones as superseded. ``push`` only appends under
a short lock: it never blocks a capture thread.

Every sensor's measured latency (``offsets_ns``, the rig's ``calibrate sync`` figures) is
subtracted from its frames' stamps as they are pushed, so FrameSets pair frames by exposure
time, not by when each sensor's frame reached the host; FrameSets carry the corrected frames.
A sensor slower than the reference then delivers its frame of the reference's exposure later
than the reference does, so in ``"reference"`` mode a tick also waits for it: until that frame
is in or the data clock (the newest uncorrected stamp, i.e. arrival) is past the instant it was
due, at most ``lookback`` after the reference's frame. Without offsets nothing waits.

``wait_for="reference"`` is the low-latency policy of the daemon: a tick is decided as soon as
the reference sensor's frame for it arrives (the selector makes that the tracked face camera,
:meth:`Synchronizer.set_reference`), and every other sensor contributes its frame nearest to the
reference time among those already buffered within ``[t_ref - lookback, t_ref + tolerance]``
(lookback default 2 periods). Waiting for all five free-running sensors costs the phase spread
of their frames (about two thirds of a period at the median) before the face is even looked
at; here a depth or side-camera frame may be up to a period older instead, and may serve two
consecutive FrameSets when its next frame is late (counted as ``reused_frames``). The lookback
is two periods so that a sensor whose frame lands 0.6 periods after the reference's is still
found when that frame is delivered ~20 ms late.
"""

from __future__ import annotations

import collections
import dataclasses
import logging
import threading
import time
from dataclasses import dataclass, field
from typing import Any, Literal, Mapping

import numpy as np

from gazetable.core.types import Frame, FrameSet
from gazetable.drivers.base import StreamInfo
from gazetable.drivers.capture import frame_problem

logger = logging.getLogger(__name__)

_SKEW_HISTORY = 2048
SyncPolicy = Literal["all", "reference"]  # decide a FrameSet when every sensor is in / the reference is


@dataclass(slots=True)
class _Sensor:
    info: StreamInfo | None
    buf: collections.deque
    last_t_ns: int | None = None
    overflow: int = 0
    bad: int = 0
    used: int = 0
    missing: int = 0
    period_ns: float = 0.0  # the sensor's own frame interval (EMA), for "no closer frame can come"
    skew_ns: collections.deque = field(default_factory=lambda: collections.deque(maxlen=_SKEW_HISTORY))
    arrive_ns: collections.deque = field(default_factory=collections.deque)  # host time of each buffered frame
    last_used_t_ns: int | None = None  # "reference" mode: the frame that went into the last FrameSet


class Synchronizer:
    """Per-sensor frames in, FrameSets out.

    Args:
        sensor_ids: the sensors every FrameSet covers.
        period_ns: nominal FrameSet period (e.g. ``1e9 / 30``).
        tolerance_ns: largest |frame time - reference time| accepted (default ``period_ns // 2``).
        grace_ns: how far past ``t_ref + tolerance`` other sensors' frames must be before a late
            sensor is declared missing (default two periods).
        host_slack_ns: when no frames arrive at all, the host clock decides this much after that
            deadline (default max(250 ms, four periods)).
        reference_sensor: the sensor the ticks snap onto (default the first of ``sensor_ids``).
        streams: expected stream shapes (else learnt from each sensor's first good frame).
        buffer_len: frames kept per sensor (oldest dropped and counted when full).
        wait_for: ``"all"`` (wait until every sensor is settled) or ``"reference"`` (decide when
            the reference sensor's frame is there; see the module doc).
        lookback_ns: in ``"reference"`` mode, how much older than the reference time another
            sensor's frame may be (default 2 periods).
        offsets_ns: per-sensor latency subtracted from every frame's stamp (see the module doc).
    """

    def __init__(self, sensor_ids: list[str], *, period_ns: int, tolerance_ns: int | None = None,
                 grace_ns: int | None = None, host_slack_ns: int | None = None, reference_sensor: str | None = None,
                 streams: Mapping[str, StreamInfo] | None = None, buffer_len: int = 8,
                 wait_for: SyncPolicy = "all", lookback_ns: int | None = None,
                 offsets_ns: Mapping[str, int] | None = None) -> None:
        if not sensor_ids:
            raise ValueError("Synchronizer needs at least one sensor id")
        if period_ns <= 0:
            raise ValueError(f"period_ns must be > 0, got {period_ns}")
        self.sensor_ids = list(sensor_ids)
        self.period_ns = int(period_ns)
        self.tolerance_ns = int(period_ns // 2 if tolerance_ns is None else tolerance_ns)
        self.grace_ns = int(2 * period_ns if grace_ns is None else grace_ns)
        self.host_slack_ns = int(max(250_000_000, 4 * period_ns) if host_slack_ns is None else host_slack_ns)
        self.reference_sensor = reference_sensor or self.sensor_ids[0]
        if self.reference_sensor not in self.sensor_ids:
            raise ValueError(f"reference sensor {self.reference_sensor!r} not in {self.sensor_ids}")
        if wait_for not in ("all", "reference"):
            raise ValueError(f"wait_for must be 'all' or 'reference', got {wait_for!r}")
        self.wait_for = wait_for
        self.lookback_ns = int(2 * period_ns if lookback_ns is None else lookback_ns)
        if self.lookback_ns < 0:
            raise ValueError(f"lookback_ns must be >= 0, got {lookback_ns}")
        streams = dict(streams or {})
        self._s = {sid: _Sensor(streams.get(sid), collections.deque(maxlen=buffer_len),
                                arrive_ns=collections.deque(maxlen=buffer_len)) for sid in self.sensor_ids}
        for sid, st in self._s.items():
            st.period_ns = 1e9 / st.info.fps if st.info is not None and st.info.fps > 0 else float(self.period_ns)
        self._cv = threading.Condition()
        self._t_ref: int | None = None
        self._snapped = False
        self._newest_ns = 0
        # False for a source paced by its consumer (a replay paced by the pipeline): only the data decide
        self.host_clock = True
        self._newest_raw_ns = 0  # newest stamp before the latency correction: the data clock of arrivals
        self._seq = 0
        self._emitted = 0
        self._complete = 0
        self._skipped = 0
        self._superseded = 0
        # decided, not yet handed out: (FrameSet, host time its last frame arrived, host time it was built)
        self._pending: collections.deque[tuple[FrameSet, int, int]] = collections.deque()
        self._complete_ns = 0  # of the FrameSet _emit built last
        # host times of the FrameSet next_latest handed out last (one consumer reads them right after)
        self.last_stamps_ns: dict[str, int] = {}
        self._unknown = 0
        self._reused = 0
        self._reference_changes = 0
        self.offsets_ns: dict[str, int] = {}
        self.set_offsets(offsets_ns or {})

    def set_offsets(self, offsets_ns: Mapping[str, int]) -> None:
        """Replace the per-sensor latencies subtracted from frame stamps (before frames flow)."""
        unknown = sorted(set(offsets_ns) - set(self._s))
        if unknown:
            raise ValueError(f"latency offsets for sensor(s) {unknown} not synchronised here ({self.sensor_ids})")
        big = {k: v for k, v in offsets_ns.items() if abs(int(v)) >= 1_000_000_000}
        if big:
            raise ValueError(f"latency offsets of 1 s or more are not a sensor latency: {big} ns")
        with self._cv:
            self.offsets_ns = {k: int(v) for k, v in offsets_ns.items() if int(v) != 0}

    # -- producer side -------------------------------------------------------------------
    def push(self, frame: Frame) -> int:
        """Add a frame (never blocks). Returns the number of old frames dropped to make room."""
        s = self._s.get(frame.sensor_id)
        with self._cv:
            if s is None:
                self._unknown += 1
                return 0
            self._newest_raw_ns = max(self._newest_raw_ns, frame.t_ns)
            offset = self.offsets_ns.get(frame.sensor_id)
            if offset:
                frame = dataclasses.replace(frame, t_ns=frame.t_ns - offset)
            problem = frame_problem(frame, s.info, s.last_t_ns)
            if problem is not None:
                s.bad += 1
                if s.bad == 1 or s.bad % 100 == 0:
                    logger.warning("sensor %s: ignoring bad frame (%s); %d so far", frame.sensor_id, problem, s.bad)
                return 0
            if s.info is None:  # learn the stream's shape from its first good frame
                h, w = frame.image_shape[:2]
                s.info = StreamInfo(frame.sensor_id, "face_cam", w, h, 1e9 / self.period_ns,
                                    frame.depth_mm is not None)
            if s.last_t_ns is not None:
                dt = frame.t_ns - s.last_t_ns
                if dt < 4 * s.period_ns:  # ignore gaps (outages) in the rate estimate
                    s.period_ns += 0.05 * (dt - s.period_ns)
            dropped = int(len(s.buf) == s.buf.maxlen)
            s.overflow += dropped
            s.buf.append(frame)
            s.arrive_ns.append(time.monotonic_ns())  # same maxlen as buf: the two stay aligned
            s.last_t_ns = frame.t_ns
            self._newest_ns = max(self._newest_ns, frame.t_ns)
            self._cv.notify_all()
        return dropped

    # -- consumer side -------------------------------------------------------------------
    def _now_ns(self) -> int:
        """The host clock, or (``host_clock`` False) the newest stamp: then the data alone decide."""
        return time.monotonic_ns() if self.host_clock else self._newest_ns

    def _first_tick(self) -> int | None:
        ref = self._s[self.reference_sensor].buf
        if ref:
            return ref[0].t_ns
        firsts = [s.buf[0].t_ns for s in self._s.values() if s.buf]
        # without the reference sensor, start from the others once it has had a period to show up
        if firsts and max(self._now_ns(), self._newest_ns) - min(firsts) > self.period_ns:
            return min(firsts)
        return None

    def _skip_stale(self) -> None:
        """Jump past due ticks that no buffered frame can serve, counting them as dropped.

        A tick is stale when its deadline has passed and every buffered frame lies beyond its
        window: emitting it would only produce an empty FrameSet.
        """
        assert self._t_ref is not None
        oldest = [s.buf[0].t_ns for s in self._s.values() if s.buf]
        if not oldest:
            return
        lead = min(oldest) - self.tolerance_ns - self._t_ref
        deadline = self._t_ref + self.tolerance_ns + self.grace_ns
        if lead > 0 and (self._newest_ns >= deadline or self._now_ns() >= deadline + self.host_slack_ns):
            n = -(-lead // self.period_ns)
            self._skipped += n
            self._t_ref = self._snap(self._t_ref + n * self.period_ns)

    def _decision(self) -> tuple[bool, int]:
        """(decide now?, ns until the deadline) for the current tick."""
        assert self._t_ref is not None
        # a sensor is settled when its newest frame is at/after t_ref, or so close before it that
        # its next frame (about one own period later) would be farther away
        ready = self._ready()
        # the data clock (newest frame seen) decides first, so a host that runs uniformly late
        # still gets complete sets; the host clock only breaks a total stall, after host_slack
        deadline = self._t_ref + self.tolerance_ns + self.grace_ns
        now = self._now_ns()
        decide = ready or self._newest_ns >= deadline or now >= deadline + self.host_slack_ns
        return decide, deadline + self.host_slack_ns - now

    def _ready(self) -> bool:
        assert self._t_ref is not None
        t = self._t_ref
        if self.wait_for == "reference":  # the reference frame of this tick is in; slower sensors: see module doc
            ref = self._s[self.reference_sensor].buf
            if not (self._snapped and ref and ref[-1].t_ns >= t):
                return False
            if not self.offsets_ns:
                return True
            due = t + self.offsets_ns.get(self.reference_sensor, 0) + self.lookback_ns
            return all(self._settled(s, t) or self._newest_raw_ns >= min(t + self.offsets_ns.get(sid, 0), due)
                       for sid, s in self._s.items())
        return all(self._settled(s, t) for s in self._s.values())

    @staticmethod
    def _settled(s: _Sensor, t: int) -> bool:
        return bool(s.buf) and (s.buf[-1].t_ns >= t or t - s.buf[-1].t_ns < 0.4 * s.period_ns)

    def _decided_by_data(self) -> bool:
        """Whether the frames already buffered decide the current tick (not the host clock)."""
        assert self._t_ref is not None
        if not any(s.buf for s in self._s.values()):
            return False
        return self._ready() or self._newest_ns >= self._t_ref + self.tolerance_ns + self.grace_ns

    def _emit(self) -> FrameSet:
        assert self._t_ref is not None
        t_ref = self._t_ref
        frames: dict[str, Frame] = {}
        missing = []
        complete_ns = 0
        for sid, s in self._s.items():
            # the reference sensor defines the tick: its own frame is never an older one reused
            by_ref = self.wait_for == "reference" and sid != self.reference_sensor
            lo = t_ref - (self.lookback_ns if by_ref else self.tolerance_ns)
            best = None
            if s.buf:
                ts = np.fromiter((f.t_ns for f in s.buf), np.int64, len(s.buf))
                err = np.where((ts >= lo) & (ts <= t_ref + self.tolerance_ns), np.abs(ts - t_ref), np.iinfo(np.int64).max)
                i = int(np.argmin(err))
                if err[i] != np.iinfo(np.int64).max:
                    best = i
            if best is None:
                missing.append(sid)
                s.missing += 1
                while s.buf and s.buf[0].t_ns < lo:
                    s.buf.popleft()
                    s.arrive_ns.popleft()
                continue
            f = s.buf[best]
            complete_ns = max(complete_ns, s.arrive_ns[best])
            # A frame serves one FrameSet and older ones are stale; by reference, the chosen one
            # stays for the next tick in case this sensor's next frame is late.
            for _ in range(best + (0 if by_ref else 1)):
                s.buf.popleft()
                s.arrive_ns.popleft()
            if by_ref:
                self._reused += f.t_ns == s.last_used_t_ns
                s.last_used_t_ns = f.t_ns
            frames[sid] = f
            s.used += 1
            s.skew_ns.append(f.t_ns - t_ref)
        fs = FrameSet(self._seq, t_ref, frames, tuple(missing))
        self._seq += 1
        self._emitted += 1
        self._complete += not missing
        self._complete_ns = complete_ns
        self._t_ref = self._snap(t_ref + self.period_ns)
        return fs

    def _snap(self, t: int) -> int:
        """``t`` moved onto the reference sensor's frame within tolerance, when there is one."""
        best = None
        for f in self._s[self.reference_sensor].buf:
            d = abs(f.t_ns - t)
            if d <= self.tolerance_ns and (best is None or d < abs(best - t)):
                best = f.t_ns
        self._snapped = best is not None
        return t if best is None else best

    def set_reference(self, sensor_id: str) -> None:
        """Make ``sensor_id`` the reference sensor from the next undecided tick on (any thread).

        The tick re-snaps onto that sensor's frames, so the ticks take up its phase."""
        if sensor_id not in self._s:
            raise ValueError(f"reference sensor {sensor_id!r} not in {self.sensor_ids}")
        with self._cv:
            if sensor_id == self.reference_sensor:
                return
            logger.debug("synchronizer: reference sensor %s -> %s", self.reference_sensor, sensor_id)
            self.reference_sensor = sensor_id
            self._reference_changes += 1
            self._snapped = False
            self._cv.notify_all()

    def next(self, timeout_s: float = 1.0) -> FrameSet | None:
        """The next FrameSet, or ``None`` when none could be decided within ``timeout_s``."""
        end = time.monotonic() + timeout_s
        with self._cv:
            while True:
                if self._t_ref is None:
                    self._t_ref = self._first_tick()
                if self._t_ref is not None:
                    if not self._snapped:
                        self._t_ref = self._snap(self._t_ref)
                    self._skip_stale()
                    decide, wait_ns = self._decision()
                    if decide:
                        return self._emit()
                else:
                    wait_ns = self.period_ns
                left = end - time.monotonic()
                if left <= 0:
                    return None
                self._cv.wait(min(left, max(wait_ns, 1_000_000) / 1e9))

    def next_latest(self, timeout_s: float = 1.0, *, backlog: int = 0) -> FrameSet | None:
        """The next of the newest FrameSets that can be decided now (waiting up to ``timeout_s``).

        A consumer that fell behind gets the present, not the backlog: every tick already
        decidable is built and all but the newest ``1 + backlog`` are counted as ``superseded``
        (dropped for the consumer, never silently); the oldest kept is returned, the others on
        the next calls, in order. ``backlog=0`` always hands out the newest; 1 lets a consumer
        with jitter around the period catch up instead of dropping, for at most one period of
        extra latency. Each frame still serves at most one FrameSet. A consumer uses either
        this or :meth:`next`, not both.
        """
        with self._cv:
            if not self._pending:
                first = self.next(timeout_s)  # the condition's lock is re-entrant; its wait releases it
                if first is None:
                    return None
                self._pending.append((first, self._complete_ns, time.monotonic_ns()))
            while True:
                self._skip_stale()
                # only ticks the buffered frames decide: in an outage the host clock would
                # otherwise drain empty ticks up to now in one call
                if not self._decided_by_data():
                    break
                fs = self._emit()
                self._pending.append((fs, self._complete_ns, time.monotonic_ns()))
            while len(self._pending) > 1 + max(0, backlog):
                self._pending.popleft()
                self._superseded += 1
            fs, complete_ns, built_ns = self._pending.popleft()
            self.last_stamps_ns = {"complete": complete_ns, "built": built_ns, "taken": time.monotonic_ns()}
            return fs

    # -- statistics ----------------------------------------------------------------------
    def stats(self) -> dict[str, Any]:
        """Counts and per-sensor skew percentiles (ms, of |frame time - reference time|)."""
        with self._cv:
            per = {}
            for sid, s in self._s.items():
                sk = np.abs(np.fromiter(s.skew_ns, np.int64, len(s.skew_ns))) / 1e6
                per[sid] = {"used": s.used, "missing": s.missing, "bad_frames": s.bad, "overflow_drops": s.overflow,
                            "skew_p50_ms": float(np.percentile(sk, 50)) if len(sk) else None,
                            "skew_p95_ms": float(np.percentile(sk, 95)) if len(sk) else None}
            return {"framesets": self._emitted, "complete": self._complete,
                    "incomplete": self._emitted - self._complete, "dropped_framesets": self._skipped,
                    "superseded": self._superseded, "pending": len(self._pending),
                    "bad_frames": sum(s.bad for s in self._s.values()), "unknown_sensor_frames": self._unknown,
                    "wait_for": self.wait_for, "reference_sensor": self.reference_sensor,
                    "reference_changes": self._reference_changes, "reused_frames": self._reused,
                    "offsets_ms": {k: v / 1e6 for k, v in self.offsets_ns.items()}, "sensors": per}
