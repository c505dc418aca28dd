"""Fault injection for tests: a :class:`FaultDevice` wraps another device, or makes synthetic
frames itself, and misbehaves on schedule.

Faults (``Fault.kind``), each triggered when the device is about to deliver frame ``at_frame``:

- ``raise``: that read raises :class:`DeviceError`; the device stays open.
- ``disconnect``: the read raises and every ``open()`` fails for ``duration_s``, then it comes back.
- ``stall``: reads return ``[]`` (honouring ``timeout_s``) for ``duration_s``.
- ``bad_shape`` / ``bad_dtype``: the next ``count`` frames have a cropped image / float32 image.
- ``backwards``: the next ``count`` frames are stamped ``jump_ns`` earlier than they should be.

The synthetic source draws moving, textured content (and a depth plane with a moving bump) so
MJPG and PNG costs are like a real scene's, not like a flat image's.
"""

from __future__ import annotations

import logging
import time
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Literal

import cv2
import numpy as np

from gazetable.core.rig import Rig
from gazetable.core.types import Frame
from gazetable.drivers.base import Device, DeviceError, StreamInfo
from gazetable.drivers.session_format import Codec, SessionWriter

logger = logging.getLogger(__name__)

FaultKind = Literal["raise", "disconnect", "stall", "bad_shape", "bad_dtype", "backwards"]


@dataclass(frozen=True, slots=True)
class Fault:
    """One scheduled misbehaviour (see the module docstring)."""

    kind: FaultKind
    at_frame: int
    duration_s: float = 0.0
    count: int = 1
    jump_ns: int = 1_000_000_000


class SyntheticScene:
    """Moving textured frames for given streams, vectorised (one roll and one circle per frame)."""

    def __init__(self, streams: list[StreamInfo], *, seed: int = 0) -> None:
        rng = np.random.default_rng(seed)
        self.streams = streams
        self._bg: dict[str, np.ndarray] = {}
        self._depth_base: dict[str, np.ndarray] = {}
        for s in streams:
            yy, xx = np.mgrid[0:s.height, 0:s.width].astype(np.float32)
            f = rng.uniform(0.01, 0.05, size=3)
            bg = np.stack([127 + 100 * np.sin(xx * f[c] + yy * f[(c + 1) % 3] + c) for c in range(3)], axis=-1)
            self._bg[s.sensor_id] = bg.astype(np.uint8)
            if s.has_depth:
                # a table plane sloping away from the camera, 600..1100 mm
                self._depth_base[s.sensor_id] = (600 + 500 * yy / max(s.height - 1, 1)).astype(np.uint16)

    def render(self, stream: StreamInfo, k: int) -> tuple[np.ndarray, np.ndarray | None]:
        bg = self._bg[stream.sensor_id]
        img = np.roll(bg, shift=(2 * k) % stream.width, axis=1)
        cx = int(stream.width * (0.5 + 0.35 * np.sin(k * 0.05)))
        cy = int(stream.height * (0.5 + 0.3 * np.cos(k * 0.07)))
        r = max(stream.height // 10, 4)
        cv2.circle(img, (cx, cy), r, (30, 200, 240), -1)
        cv2.putText(img, f"{stream.sensor_id} {k}", (10, 30), cv2.FONT_HERSHEY_SIMPLEX, 0.8, (255, 255, 255), 2)
        depth = None
        if stream.has_depth:
            depth = self._depth_base[stream.sensor_id].copy()
            cv2.circle(depth, (cx, cy), r, 450, -1)
            depth[:4, :] = 0  # a strip of invalid pixels, as real stereo has
        return img, depth


class FaultDevice(Device):
    """A device that misbehaves on schedule.

    Args:
        inner: the device to wrap; ``None`` makes synthetic frames for ``streams``.
        streams: the synthetic streams (required without ``inner``).
        faults: what goes wrong when.
        realtime: pace synthetic frames at the slowest stream's fps (else as fast as asked).
        seed: synthetic content seed.
    """

    def __init__(self, inner: Device | None = None, *, streams: list[StreamInfo] | None = None,
                 faults: list[Fault] | tuple[Fault, ...] = (), realtime: bool = True, seed: int = 0,
                 device_id: str | None = None) -> None:
        if inner is None and not streams:
            raise ValueError("FaultDevice needs an inner device or synthetic streams")
        self.inner = inner
        self._streams = list(streams or [])
        self.faults = sorted(faults, key=lambda f: f.at_frame)
        self.realtime = realtime
        self.device_id = device_id or (f"fault:{inner.device_id}" if inner is not None else "fault:synthetic")
        self._scene = SyntheticScene(self._streams, seed=seed) if inner is None else None
        self._period_ns = int(1e9 / min(s.fps for s in self._streams)) if self._streams else 0
        self._n = 0  # frames delivered so far (over reopens: the schedule is global)
        self._fired: set[int] = set()
        self._down_until = 0.0
        self._stall_until = 0.0
        self._bad: dict[str, int] = {}
        self._backwards = (0, 0)
        self._open = False
        self._next_due_ns = 0
        self.opens = 0

    def open(self) -> None:
        if time.monotonic() < self._down_until:
            raise DeviceError(f"{self.device_id}: disconnected (injected)")
        if self.inner is not None:
            self.inner.open()
        self._open = True
        self._next_due_ns = time.monotonic_ns()
        self.opens += 1

    def streams(self) -> list[StreamInfo]:
        return self.inner.streams() if self.inner is not None else list(self._streams)

    def inject(self, kind: FaultKind, *, duration_s: float = 0.0, count: int = 1) -> None:
        """Misbehave from the next frame on (any thread): a fault on demand, not on schedule."""
        fault = Fault(kind, self._n, duration_s=duration_s, count=count)
        # stable sort: it lands after every fault due by now, so the fired ones keep their indexes
        self.faults = sorted([*self.faults, fault], key=lambda f: f.at_frame)  # one assignment: atomic

    def _fire(self) -> None:
        for idx, f in enumerate(self.faults):
            if f.at_frame > self._n:
                break
            if idx in self._fired:
                continue
            self._fired.add(idx)
            logger.info("%s: injecting %s at frame %d", self.device_id, f.kind, self._n)
            if f.kind == "raise":
                raise DeviceError(f"{self.device_id}: read failed (injected)")
            if f.kind == "disconnect":
                self._down_until = time.monotonic() + f.duration_s
                self.close()
                raise DeviceError(f"{self.device_id}: disconnected (injected, {f.duration_s:.2f} s)")
            if f.kind == "stall":
                self._stall_until = time.monotonic() + f.duration_s
            elif f.kind in ("bad_shape", "bad_dtype"):
                self._bad[f.kind] = self._bad.get(f.kind, 0) + f.count
            elif f.kind == "backwards":
                self._backwards = (f.count, f.jump_ns)

    def read(self, timeout_s: float = 1.0) -> list[Frame]:
        if not self._open:
            raise DeviceError(f"{self.device_id}: read while closed")
        self._fire()
        remaining = self._stall_until - time.monotonic()
        if remaining > 0:
            time.sleep(min(remaining, timeout_s))
            return []
        frames = self.inner.read(timeout_s) if self.inner is not None else self._synthetic(timeout_s)
        if not frames:
            return frames
        self._n += 1
        return [self._corrupt(f) for f in frames]

    def _synthetic(self, timeout_s: float) -> list[Frame]:
        assert self._scene is not None
        now = time.monotonic_ns()
        if self.realtime:
            wait_s = (self._next_due_ns - now) / 1e9
            if wait_s > timeout_s:
                time.sleep(timeout_s)
                return []
            if wait_s > 0:
                time.sleep(wait_s)
            t_ns = max(self._next_due_ns, now)
        else:
            t_ns = max(self._next_due_ns, now)
        self._next_due_ns = t_ns + self._period_ns
        out = []
        for s in self._streams:
            img, depth = self._scene.render(s, self._n)
            out.append(Frame(s.sensor_id, self._n, t_ns, img, depth, None, None))
        return out

    def _corrupt(self, f: Frame) -> Frame:
        if self._bad.get("bad_shape", 0) > 0:
            self._bad["bad_shape"] -= 1
            f = replace(f, pixels=f.image[: f.image.shape[0] // 2])
        elif self._bad.get("bad_dtype", 0) > 0:
            self._bad["bad_dtype"] -= 1
            f = replace(f, pixels=f.image.astype(np.float32))
        count, jump_ns = self._backwards
        if count > 0:
            self._backwards = (count - 1, jump_ns)
            f = replace(f, t_ns=f.t_ns - jump_ns)
        return f

    def close(self) -> None:
        if self.inner is not None and self._open:
            self.inner.close()
        self._open = False


def write_synthetic_session(path: str | Path, *, streams: list[StreamInfo], duration_s: float,
                            rig: Rig | None = None, codec: Codec = "MJPG", seed: int = 0,
                            start_ns: int = 1_000_000_000, jitter_ns: int = 0) -> Path:
    """Record ``duration_s`` of synthetic frames (all streams at their own fps) into a session folder.

    Stamps start at ``start_ns`` and advance by each stream's period, plus uniform jitter of
    +-``jitter_ns`` (as USB delivery has), so replays have realistic, known timing.
    """
    scene = SyntheticScene(streams, seed=seed)
    rng = np.random.default_rng(seed + 1)
    events = []
    for s in streams:
        period_ns = 1e9 / s.fps
        n = int(round(duration_s * s.fps))
        t = start_ns + (np.arange(n) * period_ns).astype(np.int64)
        if jitter_ns:
            t = t + rng.integers(-jitter_ns, jitter_ns + 1, size=n)
        events += [(int(tk), s, k) for k, tk in enumerate(t)]
    events.sort(key=lambda e: (e[0], e[1].sensor_id))
    with SessionWriter(path, rig=rig, streams=streams, codec=codec, meta={"source": "synthetic", "seed": seed}) as w:
        for t_ns, s, k in events:
            img, depth = scene.render(s, k)
            w.write(Frame(s.sensor_id, k, t_ns, img, depth, {"k": k}, t_ns - start_ns))
    return Path(path)
