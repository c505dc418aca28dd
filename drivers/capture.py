"""Capture threads: one named thread per device, reading frames and handing them to a sink.

The thread owns the device's life: open, read, and on a :class:`DeviceError` close, back off
(exponentially, capped at ``backoff_max_s``) and reopen; a watchdog reopens a device that has
delivered nothing for ``stall_s``. A disconnect is a state, not an escaping exception: it is
logged once per outage and shows in :meth:`CaptureThread.health`.

The sink must not block. It may return an ``int``: the number of older frames it dropped to
make room (drop-oldest hand-off, e.g. ``Synchronizer.push`` or :class:`FrameQueue.put`); those
are counted as the sensor's drops.
"""

from __future__ import annotations

import collections
import logging
import os
import threading
import time
from dataclasses import dataclass, field
from typing import Callable

import numpy as np

from gazetable.core.encoded import EncodedImage
from gazetable.core.types import Frame, SensorHealth, SensorState
from gazetable.drivers.base import Device, DeviceError, StreamInfo
from gazetable.drivers.session_format import EndOfStream

logger = logging.getLogger(__name__)

Sink = Callable[[Frame], "int | bool | None"]
_BACKOFF_START_S = 0.05
NOT_OPENED = "not opened yet"
_FPS_WINDOW_S = 2.0
_DEGRADED_WINDOW_S = 2.0  # bad frames or a reconnect this recent mark the sensor degraded


def lower_thread_priority(nice: int, *, what: str) -> bool:
    """Raise the calling thread's nice value by ``nice`` (Linux: nice is per thread).

    Threads off the latency-critical path (decoding frames the face stage may never look at, the
    5 Hz map) yield the cores to it when they compete; raising nice needs no privilege (lowering
    it again would). Returns whether it took effect; a failure is logged, never raised."""
    if nice <= 0 or not hasattr(os, "setpriority"):
        return False
    try:
        tid = threading.get_native_id()
        os.setpriority(os.PRIO_PROCESS, tid, min(19, os.getpriority(os.PRIO_PROCESS, tid) + int(nice)))
        return True
    except OSError as e:
        logger.warning("%s: could not lower the thread's priority by %d: %s", what, nice, e)
        return False


class FrameQueue:
    """A bounded hand-off that drops the oldest frame when full and counts it."""

    def __init__(self, maxlen: int = 4) -> None:
        self._q: collections.deque[Frame] = collections.deque(maxlen=maxlen)
        self._cv = threading.Condition()
        self.dropped = 0

    def put(self, frame: Frame) -> int:
        with self._cv:
            dropped = int(len(self._q) == self._q.maxlen)
            self.dropped += dropped
            self._q.append(frame)
            self._cv.notify()
        return dropped

    def get(self, timeout_s: float = 1.0) -> Frame | None:
        with self._cv:
            if not self._q and not self._cv.wait_for(lambda: bool(self._q), timeout=timeout_s):
                return None
            return self._q.popleft()

    def __len__(self) -> int:
        return len(self._q)


@dataclass(slots=True)
class _SensorStats:
    expected_fps: float = 0.0
    recv_s: collections.deque = field(default_factory=lambda: collections.deque(maxlen=512))
    last_t_ns: int | None = None
    last_frame_s: float | None = None
    drops: int = 0
    bad_frames: int = 0
    last_bad_s: float = -1e9


def frame_problem(frame: Frame, info: StreamInfo | None, last_t_ns: int | None) -> str | None:
    """Why ``frame`` is unusable for its stream (shape, dtype, time order), or ``None``."""
    img = frame.pixels  # an MJPG frame is checked by its declared shape; decoding checks the rest
    if isinstance(img, EncodedImage):
        shape = img.shape
        if len(shape) != 3 or shape[2] != 3 or img.data.size == 0:
            return f"encoded image {shape} of {img.data.size} bytes is not an HxWx3 colour frame"
    elif not isinstance(img, np.ndarray) or img.dtype != np.uint8 or img.ndim != 3 or img.shape[2] != 3:
        return f"image {getattr(img, 'shape', None)} {getattr(img, 'dtype', None)} is not HxWx3 uint8"
    else:
        shape = img.shape
    if info is not None and shape[:2] != (info.height, info.width):
        return f"image {shape[1]}x{shape[0]}, stream is {info.width}x{info.height}"
    d = frame.depth_mm
    if d is not None and (not isinstance(d, np.ndarray) or d.dtype != np.uint16 or d.shape != shape[:2]):
        return f"depth {getattr(d, 'shape', None)} {getattr(d, 'dtype', None)} is not HxW uint16 like the image"
    if last_t_ns is not None and frame.t_ns <= last_t_ns:
        return f"t_ns {frame.t_ns} not after previous {last_t_ns} ({(frame.t_ns - last_t_ns) / 1e6:.1f} ms)"
    return None


class CaptureThread:
    """Reads one device on its own thread and hands every frame to ``sink``.

    Args:
        device: the device (opened by the thread).
        sink: called with each frame; must not block (see module docstring).
        stall_s: no frame for this long -> ``stalled``, close and reopen.
        first_frame_s: how long the first frame after an open may take before the device is
            reopened (at least ``stall_s``): an OAK's pipeline or a webcam's auto-exposure can take
            over a second, and reopening would only start that wait again. Health still says
            ``stalled`` after ``stall_s`` without a frame (it is the truth for the session).
        backoff_max_s: cap of the exponential reconnect backoff.
        read_timeout_s: how long one ``device.read`` may wait (bounds stop/watchdog latency).
        start: start the thread now.
        nice: added to the thread's nice value when it starts (0: unchanged).
    """

    def __init__(self, device: Device, sink: Sink, *, stall_s: float = 1.0, first_frame_s: float = 5.0,
                 backoff_max_s: float = 1.0, read_timeout_s: float = 0.2, start: bool = True, nice: int = 0) -> None:
        self.device = device
        self.nice = int(nice)
        self.sink = sink
        self.stall_s = stall_s
        self.first_frame_s = max(float(first_frame_s), float(stall_s))
        self.backoff_max_s = backoff_max_s
        self.read_timeout_s = min(read_timeout_s, stall_s / 2)
        self.log = logger.getChild(device.device_id.replace(".", "_"))
        self._lock = threading.Lock()
        self._stop = threading.Event()
        self._stats: dict[str, _SensorStats] = {}
        self._streams: dict[str, StreamInfo] = {}
        self._state: SensorState = "lost"
        self._message = NOT_OPENED
        self._reconnects = 0
        self._last_reconnect_s = -1e9
        self._opened_s: float | None = None
        self.ended = False
        try:  # sensors known before the first open show in health as "lost", by sensor id
            for info in device.streams():
                self._stats[info.sensor_id] = _SensorStats(expected_fps=info.fps)
        except Exception as e:  # e.g. a replay whose manifest is missing: keyed by device id
            self.log.debug("streams unknown before open: %s", e)
        self._thread = threading.Thread(target=self._run, name=f"capture-{device.device_id}", daemon=True)
        if start:
            self.start()

    def start(self) -> None:
        self._thread.start()

    @property
    def name(self) -> str:
        return self._thread.name

    def is_alive(self) -> bool:
        return self._thread.is_alive()

    def stop(self, timeout_s: float = 2.0) -> None:
        """Ask the thread to finish, join it and close the device."""
        self._stop.set()
        if self._thread.is_alive() and self._thread is not threading.current_thread():
            self._thread.join(timeout_s)
            if self._thread.is_alive():
                self.log.warning("capture thread %s did not stop within %.1f s", self.name, timeout_s)

    # -- thread body ---------------------------------------------------------------------
    def _set(self, state: SensorState, message: str) -> None:
        with self._lock:
            self._state, self._message = state, message

    def _open(self) -> bool:
        try:
            self.device.open()
            streams = self.device.streams()
        except DeviceError as e:
            self._safe_close()
            self._set("lost", str(e))
            if isinstance(e, EndOfStream):
                raise
            return False
        with self._lock:
            self._streams = {s.sensor_id: s for s in streams}
            for s in streams:
                st = self._stats.setdefault(s.sensor_id, _SensorStats())
                st.expected_fps = s.fps
            self._opened_s = time.monotonic()
        return True

    def _safe_close(self) -> None:
        try:
            self.device.close()
        except Exception as e:  # a broken device may fail to close; it is reopened anyway
            self.log.debug("close failed: %s", e)

    def _run(self) -> None:
        lower_thread_priority(self.nice, what=self._thread.name)
        backoff_s = _BACKOFF_START_S
        failed = False  # in an outage: log once, count a reconnect when it ends
        try:
            while not self._stop.is_set():
                if not self._open():
                    if not failed:
                        self.log.warning("%s: cannot open (%s); retrying", self.device.device_id, self._message)
                    failed = True
                    self._stop.wait(backoff_s)
                    backoff_s = min(backoff_s * 2, self.backoff_max_s)
                    continue
                if failed:
                    with self._lock:
                        self._reconnects += 1
                        self._last_reconnect_s = time.monotonic()
                    self.log.info("%s: reconnected", self.device.device_id)
                failed = False
                self._set("ok", "")
                reason = self._read_loop()
                self._safe_close()
                if reason is None:
                    break
                failed = True
                self.log.warning("%s: %s; reopening", self.device.device_id, reason)
                backoff_s = _BACKOFF_START_S
                self._stop.wait(backoff_s)
                backoff_s = min(backoff_s * 2, self.backoff_max_s)
        except EndOfStream as e:
            self._safe_close()
            self.ended = True
            self._set("lost", str(e))
            self.log.info("%s: %s", self.device.device_id, e)
        except Exception as e:  # never let one device's bug escape the thread silently
            self._safe_close()
            self._set("lost", f"capture thread failed: {e!r}")
            self.log.exception("%s: capture thread failed", self.device.device_id)

    def _read_loop(self) -> str | None:
        """Read until stop (``None``) or a failure / stall (the reason)."""
        last_frame_s = time.monotonic()
        limit_s = self.first_frame_s  # until the first frame since this open
        while not self._stop.is_set():
            try:
                frames = self.device.read(self.read_timeout_s)
            except EndOfStream:
                raise
            except DeviceError as e:
                self._set("lost", str(e))
                return f"read failed ({e})"
            now = time.monotonic()
            if not frames and self.device.held_by_consumer():
                last_frame_s = now  # waiting for the pipeline is not a stall
                continue
            if not frames:
                if now - last_frame_s > limit_s:
                    what = "no first frame" if limit_s != self.stall_s else "no frame"
                    self._set("stalled", f"{what} for {now - last_frame_s:.1f} s")
                    return f"stalled for {now - last_frame_s:.1f} s ({what})"
                continue
            last_frame_s = now
            limit_s = self.stall_s
            for f in frames:
                self._deliver(f, now)
        return None

    def _deliver(self, f: Frame, now_s: float) -> None:
        with self._lock:
            st = self._stats.setdefault(f.sensor_id, _SensorStats())
            problem = frame_problem(f, self._streams.get(f.sensor_id), st.last_t_ns)
            st.last_frame_s = now_s
            st.recv_s.append(now_s)
            if problem is not None:
                st.bad_frames += 1
                if now_s - st.last_bad_s > _DEGRADED_WINDOW_S:
                    self.log.warning("%s: bad frame: %s", f.sensor_id, problem)
                st.last_bad_s = now_s
            else:
                st.last_t_ns = f.t_ns
        # bad frames still go on: the synchronizer ignores and counts them itself
        try:
            dropped = self.sink(f)
        except Exception:  # a failing sink is logged, never kills capture
            self.log.exception("%s: sink failed", f.sensor_id)
            return
        if isinstance(dropped, int) and not isinstance(dropped, bool) and dropped > 0:
            with self._lock:
                st.drops += dropped

    # -- health --------------------------------------------------------------------------
    def health(self) -> dict[str, SensorHealth]:
        """Current health of each of the device's sensors (keyed by sensor id)."""
        now = time.monotonic()
        t_ns = time.monotonic_ns()
        out = {}
        try:
            source = self.device.source_drops()
        except Exception:  # a device's bookkeeping must never break health reporting
            source = {}
        with self._lock:
            stats = self._stats or {self.device.device_id: _SensorStats()}
            for sid, st in stats.items():
                recent = [t for t in st.recv_s if now - t <= _FPS_WINDOW_S]
                span = min(_FPS_WINDOW_S, now - (self._opened_s or now))
                fps = len(recent) / span if span > 0.2 else 0.0
                age = now - st.last_frame_s if st.last_frame_s is not None else float("inf")
                state, msg = self._state, self._message
                if state == "ok":
                    since = now - (self._opened_s or now) if st.last_frame_s is None else age
                    if since > self.stall_s:
                        state, msg = "stalled", f"no frame for {since:.1f} s"
                    elif now - st.last_bad_s < _DEGRADED_WINDOW_S:
                        state, msg = "degraded", f"{st.bad_frames} bad frames"
                    elif now - self._last_reconnect_s < _DEGRADED_WINDOW_S:
                        state, msg = "degraded", "reconnected"
                    elif st.expected_fps and span >= 1.0 and fps < 0.5 * st.expected_fps:
                        state, msg = "degraded", f"{fps:.1f} fps of {st.expected_fps:.0f}"
                out[sid] = SensorHealth(sid, state, round(fps, 2), st.drops + source.get(sid, 0), self._reconnects,
                                        age if age != float("inf") else -1.0,  # -1: no frame yet
                                        st.bad_frames, msg, t_ns)
        return out


def failed_to_open(captures: list[CaptureThread], sensor_id: str) -> bool:
    """Whether the device of ``sensor_id`` failed an open (it is retried; a caller waiting for its
    first frame need not wait longer), as opposed to still opening (an OAK boots for seconds)."""
    for c in captures:
        h = c.health().get(sensor_id)
        if h is not None:
            return h.state == "lost" and h.message not in ("", NOT_OPENED)
    return False
