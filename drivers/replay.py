"""Plays a recorded session folder (drivers/session_format.py) as a :class:`Device`.

Recorded host stamps are shifted onto the current host clock: ``t_ns = start_ns + (t_rec -
t0) / speed`` where ``t0`` is the session's first stamp over all streams, so the recorded
intervals are reproduced exactly at speed 1 and several ``ReplayDevice`` objects given the same
``start_ns`` (one per sensor, like a real rig) stay aligned. ``realtime=False`` plays as fast as
frames decode. Damage (a truncated index, a short video, a broken depth PNG) surfaces as a
:class:`SessionFormatError` naming the file once playback reaches it; frames before it play.
"""

from __future__ import annotations

import json
import logging
import os
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Literal

import cv2
import numpy as np

from gazetable.core.encoded import EncodedImage
from gazetable.core.types import Frame
from gazetable.drivers.base import Device, StreamInfo
from gazetable.drivers.pace import ConsumerPace
from gazetable.drivers.session_format import (EndOfStream, SessionFormatError, SessionManifest, SessionStream,
                                              read_manifest)

logger = logging.getLogger(__name__)

_GROUP_NS = 1_000_000  # frames this close in recorded time are delivered by one read()


@dataclass(slots=True)
class _Index:
    seq: np.ndarray
    t_ns: np.ndarray
    device_t_ns: list[int | None]
    truth: list[Any]
    error: SessionFormatError | None


def read_index(path: Path, *, expected_count: int | None = None) -> _Index:
    """All whole lines of one ``<sensor>.jsonl``; a damaged line ends it with a deferred error."""
    seq: list[int] = []
    t: list[int] = []
    dev: list[int | None] = []
    truth: list[Any] = []
    error = None
    try:
        text = path.read_text(encoding="utf-8")
    except FileNotFoundError:
        raise SessionFormatError(f"{path}: missing frame index") from None
    except UnicodeDecodeError as e:
        raise SessionFormatError(f"{path}: not UTF-8 ({e})") from None
    lines = text.split("\n")
    complete_tail = text.endswith("\n") or not text
    for n, line in enumerate(lines[:-1] if complete_tail else lines, start=1):
        try:
            rec = json.loads(line)
            s, tn = rec["seq"], rec["t_ns"]
            if not isinstance(s, int) or not isinstance(tn, int):
                raise ValueError("seq/t_ns not integers")
            if t and tn <= t[-1]:
                raise ValueError(f"t_ns {tn} not after previous {t[-1]}")
        except (ValueError, KeyError, TypeError) as e:
            error = SessionFormatError(f"{path}: line {n} is damaged ({e}); {len(t)} frames before it play")
            break
        seq.append(s)
        t.append(tn)
        dev.append(rec.get("device_t_ns"))
        truth.append(rec.get("truth"))
    if error is None and expected_count is not None and len(t) < expected_count:
        error = SessionFormatError(f"{path}: has {len(t)} frames, manifest says {expected_count}")
    return _Index(np.asarray(seq, np.int64), np.asarray(t, np.int64), dev, truth, error)


class ReplayDevice(Device):
    """A recorded session as a device delivering all (or the chosen) recorded streams.

    Args:
        path: the session folder.
        realtime: pace frames at their recorded timing (divided by ``speed``); else as fast as possible.
        loop: start over at the end (stamps keep increasing) instead of raising :class:`EndOfStream`.
        speed: playback speed factor (realtime only affects pacing; stamps follow the playback clock).
        sensors: replay only these sensor ids (default: all).
        start_ns: host time the session's first stamp maps to (default: when :meth:`open` runs).
        timestamps: ``"shifted"`` (onto the host clock, above) or ``"recorded"`` (verbatim).
        max_lag_s: in realtime, frames this overdue are skipped (counted in ``skipped``).
        pace: without realtime, hold each frame until the consumer is near it (drivers/pace.py):
            every FrameSet processed, as fast as the pipeline takes them.
        depth_cache: decode each depth folder once into a raw ``.<sensor>.depth.u16`` file beside
            it and play depth from that raw file (a real OAK delivers raw depth; inflating a
            640x400 16-bit PNG costs ~4 ms a frame, which a looped demo or benchmark need not
            pay again every lap). A read-only session folder falls back to the PNGs.
    """

    def __init__(self, path: str | Path, *, realtime: bool = True, loop: bool = False, speed: float = 1.0,
                 sensors: list[str] | None = None, start_ns: int | None = None,
                 timestamps: Literal["shifted", "recorded"] = "shifted", max_lag_s: float = 0.1,
                 device_id: str | None = None, depth_cache: bool = False, encoded: bool = False,
                 pace: ConsumerPace | None = None) -> None:
        if speed <= 0:
            raise ValueError(f"replay speed must be > 0, got {speed}")
        if loop and timestamps == "recorded":
            raise ValueError("loop=True needs timestamps='shifted' (recorded stamps would repeat)")
        self.path = Path(path)
        self.realtime, self.loop, self.speed = realtime, loop, float(speed)
        self.max_lag_ns = int(max_lag_s * 1e9)
        self._sensors = sensors
        self._start_ns_arg = start_ns
        self._timestamps = timestamps
        self.device_id = device_id or f"replay:{self.path.name}"
        self._manifest: SessionManifest | None = None
        self._streams: list[SessionStream] = []
        self._caps: list[cv2.VideoCapture | None] = []
        self._decoded: list[int] = []
        self._indexes: list[_Index] = []
        self._sched_t = np.zeros(0, np.int64)
        self._sched_k = np.zeros(0, np.int64)
        self._sched_i = np.zeros(0, np.int64)
        self._deferred: SessionFormatError | None = None
        self._pos = 0
        self._lap = 0
        self._t0 = 0
        self._lap_ns = 0
        self._start_ns = 0
        self.skipped = 0
        self.skipped_by_sensor: dict[str, int] = {}
        self.depth_cache = depth_cache
        # MJPG frames handed out as their JPEG (decoded by whoever looks: core/encoded.py), as a
        # webcam in raw mode does; FFV1 videos are always decoded here
        self.encoded = encoded
        self.pace = pace
        self._depth_maps: list[tuple[Any, int] | None] = []

    @property
    def manifest(self) -> SessionManifest:
        if self._manifest is None:
            self._manifest = read_manifest(self.path)
        return self._manifest

    def open(self) -> None:
        self.close()
        m = read_manifest(self.path)
        self._manifest = m
        if not m.complete:
            logger.warning("%s: recording was not closed cleanly; playing what is there", self.path)
        wanted = self._sensors or [s.info.sensor_id for s in m.streams]
        self._streams = [m.stream(sid) for sid in wanted]
        self._indexes = [read_index(self.path / s.frames, expected_count=s.frame_count) for s in self._streams]
        # t0 and the lap length over all recorded streams keep devices replaying different
        # sensors of one session aligned, lap after lap
        own = dict(zip([s.info.sensor_id for s in self._streams], self._indexes))
        edges = []  # (first, last, period) per stream with frames
        for s in m.streams:
            ix = own.get(s.info.sensor_id)
            if ix is None:
                e = _edge_stamps(self.path / s.frames)
            else:
                e = (int(ix.t_ns[0]), int(ix.t_ns[-1])) if len(ix.t_ns) else None
            if e is not None:
                edges.append((e[0], e[1], int(1e9 / s.info.fps)))
        if not edges:
            raise SessionFormatError(f"{self.path}: no frames recorded")
        self._t0 = min(e[0] for e in edges)
        # The longest stream's own span plus its period: each sensor's frames stay a period apart
        # across the seam. (The spread of the sensors' phases added on top, as before, left every
        # stream but the latest-starting one a gap of over a period there: one incomplete
        # FrameSet per lap in bench/end_to_end.py's 20 s loop.)
        self._lap_ns = max(last - first + period for first, last, period in edges)
        self._build_schedule()
        self._open_captures()
        self._depth_maps = [self._depth_map(s, len(ix.t_ns)) if self.depth_cache else None
                            for s, ix in zip(self._streams, self._indexes)]
        self._start_ns = time.monotonic_ns() if self._start_ns_arg is None else int(self._start_ns_arg)
        # a reopen (after a stall) of a looping realtime replay resumes in the current lap
        behind_ns = (time.monotonic_ns() - self._start_ns) * self.speed
        self._lap = int(behind_ns // self._lap_ns) if self.loop and self.realtime and behind_ns > 0 else 0
        logger.info("replaying %s: %s, %d frames", self.path, [s.info.sensor_id for s in self._streams],
                    len(self._sched_t))

    def _build_schedule(self) -> None:
        ts, ks, iis = [], [], []
        cut = None  # a damaged index ends playback after its last whole frame
        self._deferred = None
        for k, ix in enumerate(self._indexes):
            ts.append(ix.t_ns)
            ks.append(np.full(len(ix.t_ns), k, np.int64))
            iis.append(np.arange(len(ix.t_ns), dtype=np.int64))
            if ix.error is not None:
                last = int(ix.t_ns[-1]) if len(ix.t_ns) else self._t0 - 1
                if cut is None or last < cut:
                    cut, self._deferred = last, ix.error
        t, k, i = np.concatenate(ts), np.concatenate(ks), np.concatenate(iis)
        order = np.lexsort((k, t))
        t, k, i = t[order], k[order], i[order]
        if cut is not None:
            keep = t <= cut
            t, k, i = t[keep], k[keep], i[keep]
        self._sched_t, self._sched_k, self._sched_i = t, k, i
        self._pos = 0

    def _open_captures(self) -> None:
        for cap in self._caps:
            if cap is not None:
                cap.release()
        self._caps, self._decoded = [], []
        for s in self._streams:
            vp = self.path / s.video
            if not vp.is_file():
                raise SessionFormatError(f"{vp}: missing video")
            cap = open_video(vp, s.codec, raw=self.encoded)
            if not cap.isOpened():
                raise SessionFormatError(f"{vp}: cannot open video")
            self._caps.append(cap)
            self._decoded.append(0)

    def streams(self) -> list[StreamInfo]:
        if not self._streams:
            m = self.manifest
            wanted = self._sensors or [s.info.sensor_id for s in m.streams]
            return [m.stream(sid).info for sid in wanted]
        return [s.info for s in self._streams]

    def _host_ns(self, t_rec: int) -> int:
        return self._start_ns + int((t_rec - self._t0 + self._lap * self._lap_ns) / self.speed)

    def read(self, timeout_s: float = 1.0) -> list[Frame]:
        if not self._caps:
            raise SessionFormatError(f"{self.path}: replay read before open")
        if self._pos >= len(self._sched_t):
            if self._deferred is not None:
                raise self._deferred
            if not self.loop:
                raise EndOfStream(f"{self.path}: end of session")
            self._lap += 1
            self._open_captures()
            self._pos = 0
        if self.realtime:
            self._skip_late()
            if self._pos >= len(self._sched_t):
                return []
        t_first = int(self._sched_t[self._pos])
        if self.pace is not None and not self.realtime and not self.pace.wait(self._host_ns(t_first), timeout_s):
            return []
        if self.realtime:
            wait_s = (self._host_ns(t_first) - time.monotonic_ns()) / 1e9
            if wait_s > timeout_s:
                time.sleep(max(timeout_s, 0.0))
                return []
            if wait_s > 0:
                time.sleep(wait_s)
        end = int(np.searchsorted(self._sched_t, t_first + _GROUP_NS, side="right"))
        frames = []
        seen: set[int] = set()
        while self._pos < end:
            k = int(self._sched_k[self._pos])
            if k in seen:  # one frame per sensor per read
                break
            seen.add(k)
            frames.append(self._decode(k, int(self._sched_i[self._pos])))
            self._pos += 1
        return frames

    def _skip_late(self) -> None:
        """Drop frames already ``max_lag_ns`` overdue, as a camera does when the host is slow.

        Skipped MJPG frames are only demuxed, not decoded, so a slow host catches up.
        """
        now = time.monotonic_ns()
        while self._pos < len(self._sched_t) - 1 and now - self._host_ns(int(self._sched_t[self._pos])) > self.max_lag_ns:
            k, i = int(self._sched_k[self._pos]), int(self._sched_i[self._pos])
            cap = self._caps[k]
            if self._decoded[k] != i or not cap.grab():
                vp = self.path / self._streams[k].video
                raise SessionFormatError(f"{vp}: video ends after {i} frames but "
                                         f"{self.path / self._streams[k].frames} lists {len(self._indexes[k].t_ns)}")
            self._decoded[k] += 1
            self._pos += 1
            self.skipped += 1
            sid = self._streams[k].info.sensor_id
            self.skipped_by_sensor[sid] = self.skipped_by_sensor.get(sid, 0) + 1
            if self.skipped == 1 or self.skipped % 100 == 0:
                logger.warning("%s: host too slow for realtime replay, %d frames skipped", self.device_id, self.skipped)

    def source_drops(self) -> dict[str, int]:
        return dict(self.skipped_by_sensor)

    def held_by_consumer(self) -> bool:
        return self.pace is not None and self.pace.holding

    @property
    def start_ns(self) -> int:
        """The host time the session's first stamp maps to (valid after :meth:`open`)."""
        return self._start_ns

    def _decode(self, k: int, i: int) -> Frame:
        s, ix, cap = self._streams[k], self._indexes[k], self._caps[k]
        info = s.info
        vp = self.path / s.video
        if self._decoded[k] != i:  # the schedule reads each video strictly in order
            raise SessionFormatError(f"{vp}: out-of-order read (frame {i}, at {self._decoded[k]})")
        ok, img = cap.read()
        if not ok or img is None:
            raise SessionFormatError(f"{vp}: video ends after {i} frames but {self.path / s.frames} "
                                     f"lists {len(ix.t_ns)}")
        if self.encoded and s.codec == "MJPG":  # the packet is the frame's JPEG; decoded when looked at
            img = EncodedImage(img.reshape(-1).copy(), (info.height, info.width, 3),
                               source=f"{vp} frame {i}")
        elif img.shape != (info.height, info.width, 3):
            raise SessionFormatError(f"{vp}: frame {i} is {img.shape}, manifest says "
                                     f"{info.width}x{info.height}")
        self._decoded[k] += 1
        depth = None
        raw = self._depth_maps[k] if k < len(self._depth_maps) else None
        if info.has_depth and s.depth is not None and raw is not None and i < raw[1]:
            depth = np.empty((info.height, info.width), np.uint16)
            # pread into a fresh array: no mapping to pin, so RSS stays the frames in flight
            if os.preadv(raw[0].fileno(), [depth], i * depth.nbytes) != depth.nbytes:
                raise SessionFormatError(f"{raw[0].name}: depth cache shorter than its size said")
        elif info.has_depth and s.depth is not None:
            png = self.path / s.depth / f"{i:06d}.png"
            depth = cv2.imread(str(png), cv2.IMREAD_UNCHANGED)
            if depth is None:
                raise SessionFormatError(f"{png}: missing or unreadable depth PNG")
            if depth.dtype != np.uint16 or depth.shape != (info.height, info.width):
                raise SessionFormatError(f"{png}: depth is {depth.shape} {depth.dtype}, expected "
                                         f"({info.height}, {info.width}) uint16")
        t_rec = int(ix.t_ns[i])
        t_ns = t_rec if self._timestamps == "recorded" else self._host_ns(t_rec)
        return Frame(info.sensor_id, int(ix.seq[i]) + self._lap * len(ix.t_ns), t_ns, img, depth,
                     ix.truth[i], ix.device_t_ns[i])

    def _depth_map(self, s: SessionStream, n: int) -> tuple[Any, int] | None:
        """The raw depth cache of stream ``s`` (built on first use) as (open file, frames), or
        None to decode PNGs.

        Frames up to the first unreadable PNG are cached; later ones decode (and fail) as usual.
        """
        info = s.info
        if not info.has_depth or s.depth is None or n == 0:
            return None
        raw = self.path / f".{info.sensor_id}.depth.u16"
        frame_bytes = info.height * info.width * 2
        if not raw.is_file() or raw.stat().st_size % frame_bytes or raw.stat().st_mtime < \
                (self.path / s.depth).stat().st_mtime:
            t0 = time.monotonic()
            tmp = raw.with_name(f"{raw.name}.{os.getpid()}.partial")  # two players may build it at once
            try:
                with open(tmp, "wb") as f:
                    for i in range(n):
                        d = cv2.imread(str(self.path / s.depth / f"{i:06d}.png"), cv2.IMREAD_UNCHANGED)
                        if d is None or d.dtype != np.uint16 or d.shape != (info.height, info.width):
                            break
                        f.write(np.ascontiguousarray(d).tobytes())
                tmp.replace(raw)
            except OSError as exc:
                logger.warning("%s: cannot write the depth cache (%s); decoding PNGs", raw, exc)
                return None
            logger.info("%s: depth cache built in %.1f s", raw, time.monotonic() - t0)
        count = raw.stat().st_size // frame_bytes
        return (open(raw, "rb"), count) if count else None  # noqa: SIM115 - closed in close()

    def close(self) -> None:
        for entry in self._depth_maps:
            if entry is not None:
                entry[0].close()
        self._depth_maps = []
        for cap in self._caps:
            if cap is not None:
                cap.release()
        self._caps = []


def open_video(path: Path, codec: str, *, raw: bool = False) -> cv2.VideoCapture:
    """A reader for a session video: OpenCV's own MJPEG demuxer (libjpeg-turbo decode, and a
    grab that does not decode, so skipping is free) for MJPG; FFmpeg for FFV1. ``raw`` (MJPG
    only): FFmpeg's demuxer handing out each frame's JPEG undecoded (``CAP_PROP_FORMAT`` -1)."""
    if raw and codec == "MJPG":
        cap = cv2.VideoCapture(str(path), cv2.CAP_FFMPEG)
        if cap.isOpened() and not cap.set(cv2.CAP_PROP_FORMAT, -1):
            raise SessionFormatError(f"{path}: this OpenCV build cannot demux MJPG without decoding")
        return cap
    return cv2.VideoCapture(str(path), cv2.CAP_OPENCV_MJPEG if codec == "MJPG" else cv2.CAP_FFMPEG)


def _edge_stamps(path: Path) -> tuple[int, int] | None:
    """First and last ``t_ns`` of an index without parsing all of it (None when empty)."""
    try:
        with path.open("rb") as f:
            first = f.readline()
            f.seek(0, 2)
            size = f.tell()
            f.seek(max(0, size - 65536))
            tail = f.read().splitlines()
    except FileNotFoundError:
        raise SessionFormatError(f"{path}: missing frame index") from None
    if not first.strip():
        return None
    stamps = []
    for line in (first, *reversed(tail)):
        try:
            stamps.append(int(json.loads(line)["t_ns"]))
        except (ValueError, KeyError, TypeError):
            continue  # a damaged tail: the last whole line counts
        if len(stamps) == 2:
            return stamps[0], stamps[1]
    if not stamps:
        raise SessionFormatError(f"{path}: line 1 is damaged")
    return stamps[0], stamps[0]
