"""Each sensor's latency from the event box's LED flashes (``gazetable calibrate sync``).

The devices run through the service's own capture threads while the box is told to flash N
times. The first flashes locate the LED in every colour stream (on shrunken copies,
``eventbox_sync.locate_led``); from then on each stream's frames are scored in that spot only,
as they arrive (``FlashDetector``), so nothing but scores is kept. The box's onset stamps are
put on the host clock by a fit of its clock to pings taken before, between and after the
flashes (``eventbox_clock``), and each sensor's lag is the mean of its first- and last-lit
frame edges against those onsets (``eventbox_sync.latency_offsets``). A flash lasts three and a
half frame periods, so the two edges' frame-phase errors cancel to within a quarter period per
flash, and the onsets fall at random phases (random gaps), so the median over the flashes
converges on the latency.
"""

from __future__ import annotations

import dataclasses
import logging
import math
import queue
import threading
import time
from dataclasses import dataclass
from typing import Callable, Sequence

import cv2
import numpy as np

from gazetable.calibration.errors import CalibrationError
from gazetable.calibration.sync_box import BoxLink, FlashReply
from gazetable.core.rig import Rig, SensorLatency
from gazetable.core.types import Frame, Marker
from gazetable.drivers.base import Device
from gazetable.drivers.capture import CaptureThread, failed_to_open
from gazetable.drivers.eventbox_clock import BoxClockFit, PingSample, fit_box_clock
from gazetable.drivers.eventbox_sync import FlashDetector, LatencyOffset, latency_offsets, locate_led

logger = logging.getLogger(__name__)

LOCATE_WIDTH_PX = 320  # the locating copies are shrunk to at most this width
# Exchanges for the box's clock (drivers/eventbox_clock.py): its envelope needs some quick ones
# in every stretch of the measurement; a ping takes a few milliseconds.
PINGS_AROUND = 20
PINGS_PER_FLASH = 3


@dataclass(frozen=True, slots=True)
class SyncPlan:
    """How the measurement runs (the CLI's options).

    ``fps``: the cameras' frame rate, which sets the flash length (three and a half periods) and
    the quiet time after each flash's latest possible sighting (three periods and 0.1 s, then a
    random part up to ``gap_extra_s`` so the onsets fall at random frame phases). ``stall_s``: a
    device without a frame this long has stalled (only then is it reopened, and one that was is
    reported); after the last flash, frames still on their way are awaited until none comes this long.
    """

    fps: float = 30.0
    flashes: int = 16
    locate_flashes: int = 4
    max_lag_ms: float = 300.0
    gap_extra_s: float = 0.15
    min_rise: float = 40.0
    first_frame_s: float = 60.0  # the longest wait for a device still opening
    stall_s: float = 10.0
    seed: int = 0

    @property
    def flash_ms(self) -> int:
        return int(round(3.5 * 1000.0 / self.fps))

    def seen_by_ns(self, sent_ns: int) -> int:
        """Host time by which every camera has had its last sight of a flash sent at ``sent_ns``."""
        return sent_ns + int((self.flash_ms + self.max_lag_ms) * 1e6 + 1e9 / self.fps)

    def gap_s(self, rng: np.random.Generator) -> float:
        """Onset to onset: the flash, the largest lag, three periods, 0.1 s and a random part."""
        return (self.flash_ms + self.max_lag_ms) / 1000.0 + 3.0 / self.fps + 0.1 + float(
            rng.uniform(0.0, self.gap_extra_s))


@dataclass(frozen=True, slots=True)
class SensorSync:
    """One sensor's outcome: its latency, or the problem that kept it from being measured."""

    sensor_id: str
    latency: LatencyOffset | None
    frames: int
    problem: str = ""


@dataclass(frozen=True, slots=True)
class SyncResult:
    sensors: dict[str, SensorSync]
    clock: BoxClockFit
    flashes: tuple[Marker, ...]
    flash_ms: int

    @property
    def ok(self) -> bool:
        return all(not s.problem for s in self.sensors.values())


@dataclass(slots=True)
class _Stream:
    small: list[Frame] = dataclasses.field(default_factory=list)
    scale: float = 1.0
    detector: FlashDetector | None = None
    frames: int = 0
    newest_ns: int = 0
    problem: str = ""


class _Scorer:
    """Consumes the capture threads' frames on its own thread (their sinks never block)."""

    def __init__(self, sensor_ids: Sequence[str], plan: SyncPlan) -> None:
        self.plan = plan
        self.streams = {sid: _Stream() for sid in sensor_ids}
        self.q: queue.Queue[Frame] = queue.Queue(maxsize=512)
        self.dropped = 0
        self.locate_marks: list[Marker] | None = None  # set once the locating flashes are done
        self.locate_end_ns = 0
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name="sync-scorer", daemon=True)
        self._thread.start()

    def sink(self, frame: Frame) -> int:
        try:
            self.q.put_nowait(frame)
            return 0
        except queue.Full:
            self.dropped += 1
            return 1

    def stop(self) -> None:
        self._stop.set()
        self._thread.join(timeout=10.0)

    def _run(self) -> None:
        while not (self._stop.is_set() and self.q.empty()):
            try:
                f = self.q.get(timeout=0.1)
            except queue.Empty:
                continue
            st = self.streams.get(f.sensor_id)
            if st is None or st.problem:
                continue
            st.frames += 1
            st.newest_ns = max(st.newest_ns, f.t_ns)
            try:
                self._score(f, st)
            except ValueError as exc:  # e.g. not a colour frame
                st.problem = str(exc)

    def _score(self, f: Frame, st: _Stream) -> None:
        if st.detector is not None:
            st.detector.push(f)
            return
        if self.locate_marks is not None and f.t_ns > self.locate_end_ns:
            self._locate(f.sensor_id, st)
            if st.detector is not None:
                st.detector.push(f)
            return
        img = f.image
        st.scale = max(1.0, img.shape[1] / LOCATE_WIDTH_PX)
        small = cv2.resize(img, None, fx=1 / st.scale, fy=1 / st.scale, interpolation=cv2.INTER_AREA) \
            if st.scale > 1 else img
        st.small.append(Frame(f.sensor_id, f.seq, f.t_ns, small))

    def _locate(self, sid: str, st: _Stream) -> None:
        assert self.locate_marks is not None
        try:
            x, y, w, h = locate_led(st.small, self.locate_marks, downscale=1, box_px=max(8, int(48 / st.scale)),
                                    max_lag_ns=int(self.plan.max_lag_ms * 1e6))
        except ValueError as exc:
            st.problem = f"the LED was not located ({exc})"
            return
        finally:
            st.small = []
        s = st.scale
        roi = (int(x * s), int(y * s), max(1, int(math.ceil(w * s))), max(1, int(math.ceil(h * s))))
        st.detector = FlashDetector(roi_px=roi, downscale=1, min_rise=self.plan.min_rise)
        logger.info("sync: %s LED at x=%d y=%d (%dx%d px)", sid, *roi)


def measure_sync(devices: Sequence[Device], box: BoxLink, *, sensor_ids: Sequence[str], plan: SyncPlan,
                 progress: Callable[[str], None] = lambda _m: None) -> SyncResult:
    """Run the devices, flash the box ``plan.locate_flashes + plan.flashes`` times, measure every sensor."""
    rng = np.random.default_rng(plan.seed)
    scorer = _Scorer(sensor_ids, plan)
    # a reopened device would start its stream afresh mid-measurement: only a long stall reopens it
    captures = [CaptureThread(d, scorer.sink, stall_s=plan.stall_s, first_frame_s=plan.first_frame_s)
                for d in devices]
    pings: list[PingSample] = []
    replies: list[FlashReply] = []
    try:
        deadline = time.monotonic() + plan.first_frame_s
        while time.monotonic() < deadline and not all(s.frames or failed_to_open(captures, sid)
                                                      for sid, s in scorer.streams.items()):
            pings.append(box.ping())
            time.sleep(0.1)
        silent = [sid for sid, s in scorer.streams.items() if not s.frames]
        if silent:
            why = "; ".join(f"{k}: {h.message}" for c in captures for k, h in c.health().items() if h.message)
            raise CalibrationError(f"no frames from {', '.join(silent)} ({why or 'none within the wait'})",
                                   todo="run `gazetable doctor` to see which device fails and why")
        pings += [box.ping() for _ in range(PINGS_AROUND)]
        total = plan.locate_flashes + plan.flashes
        for k in range(total):
            replies.append(box.flash(plan.flash_ms))
            pings += [box.ping() for _ in range(PINGS_PER_FLASH)]
            if k == plan.locate_flashes - 1:  # send times bound the onsets closely enough to locate
                scorer.locate_end_ns = plan.seen_by_ns(replies[-1].sent_ns)
                scorer.locate_marks = [Marker(r.sent_ns, "sync_flash", "event_box", f"dur_ms={r.duration_ms}")
                                       for r in replies]
            progress(f"flash {k + 1}/{total}")
            time.sleep(max(0.0, plan.gap_s(rng) - (time.monotonic_ns() - replies[-1].sent_ns) / 1e9))
        pings += [box.ping() for _ in range(PINGS_AROUND)]
        end_ns = plan.seen_by_ns(replies[-1].sent_ns)
        last, last_change = -1, time.monotonic()
        while any(s.newest_ns < end_ns and not s.problem for s in scorer.streams.values()):
            count = sum(s.frames for s in scorer.streams.values())
            if count != last:
                last, last_change = count, time.monotonic()
            elif time.monotonic() - last_change > plan.stall_s:
                break
            time.sleep(0.1)
        reconnected = {sid: h for c in captures for sid, h in c.health().items() if h.reconnects}
    finally:
        for c in captures:
            c.stop()
        scorer.stop()
    for sid, h in reconnected.items():
        if sid in scorer.streams and not scorer.streams[sid].problem:
            scorer.streams[sid].problem = f"its device reconnected during the measurement ({h.message or 'stalled'})"
    clock = fit_box_clock(pings + [PingSample(r.sent_ns, r.received_ns, r.box_ms) for r in replies])
    marks = tuple(Marker(clock.host_ns(r.box_ms), "sync_flash", "event_box", f"dur_ms={r.duration_ms}")
                  for r in replies[plan.locate_flashes:])
    return SyncResult(_outcomes(scorer, marks, plan), clock, marks, plan.flash_ms)


def _outcomes(scorer: _Scorer, marks: Sequence[Marker], plan: SyncPlan) -> dict[str, SensorSync]:
    out = {}
    need = max(3, math.ceil(plan.flashes / 2))
    for sid, st in scorer.streams.items():
        problem, lat = st.problem, None
        if not problem and st.detector is None:
            problem = "delivered no frame after the locating flashes"
        if not problem and st.detector is not None:
            lat = latency_offsets(marks, st.detector, max_lag_ns=int(plan.max_lag_ms * 1e6)).get(sid)
            if lat is None:
                problem = (f"never saw the LED in {plan.flashes} flashes: put the event box where this camera "
                           f"sees it (or lower --min-rise from {plan.min_rise:g} for a far LED)")
            elif lat.flashes_used < need:
                problem = f"saw only {lat.flashes_used} of {plan.flashes} flashes (needs {need}): check its view of the LED"
        out[sid] = SensorSync(sid, lat, st.frames, problem)
    return out


def rig_with_latencies(rig: Rig, result: SyncResult, *, date: str, serials: dict[str, str]) -> Rig:
    """``rig`` with every measured sensor's latency (and the serial of the device measured)."""
    sensors = dict(rig.sensors)
    for sid, s in result.sensors.items():
        if s.latency is None:
            continue
        lat = SensorLatency(s.latency.offset_ns, s.latency.spread_ns, s.latency.flashes_used, date)
        sensors[sid] = dataclasses.replace(rig.sensor(sid), latency=lat, serial=serials.get(sid, rig.sensor(sid).serial))
    return dataclasses.replace(rig, sensors=sensors)
