"""Replaying a gaze session (a DREAM import, ``gazetable.gaze_session/1``): no video, only rays.

:class:`GazeSessionDevice` delivers one small blank frame per recorded ray for one sensor of
the rig (the one the DREAM frame was taken as), so the daemon's synchronizer, stages, store
and dashboard run as for any session; :meth:`GazeSessionDevice.ray` hands the composition
root's gaze stage the ray of a frame (by its sequence number), re-stamped to the frame's time.
As fast as possible (``realtime=False``), it delivers a frame only once the stage has taken the
ray of one at most :data:`FAST_SLACK` frames before it, so no ray is lost to a busy pipeline.
"""

from __future__ import annotations

import json
import logging
import threading
import time
from pathlib import Path

import numpy as np

from gazetable.core.types import Frame, GazeRay
from gazetable.drivers.base import Device, DeviceError, StreamInfo
from gazetable.drivers.session_format import EndOfStream
from gazetable.drivers.dream_session import FORMAT, GazeSession, GazeSessionError, load_gaze_session

logger = logging.getLogger(__name__)

BLANK_PX = (8, 8)  # the stand-in frame (no stage looks at its pixels)
FAST_SLACK = 2  # frames delivered ahead of the last ray taken, as fast as possible


def is_gaze_session(path: str | Path) -> bool:
    """Whether ``path`` is a gaze session folder (its manifest names the gaze session format)."""
    try:
        return json.loads((Path(path) / "manifest.json").read_text(encoding="utf-8")).get("format") == FORMAT
    except (OSError, ValueError, AttributeError):
        return False


class GazeSessionDevice(Device):
    """A gaze session as a device of one stream.

    Args:
        path: the gaze session folder.
        sensor_id: the rig sensor the rays were measured from (their frames carry its id).
        role: that sensor's role.
        realtime: pace frames at the recorded rate (else as fast as the pipeline takes them,
            stamped on the recorded timeline so durations stay the recorded ones).
        loop: start again at the end.
        device_id: the id in logs and health.
    """

    def __init__(self, path: str | Path, *, sensor_id: str, role: str = "child_depth", realtime: bool = True,
                 loop: bool = False, device_id: str | None = None) -> None:
        self.path = Path(path)
        try:
            self.session: GazeSession = load_gaze_session(self.path)
        except GazeSessionError as exc:
            raise DeviceError(str(exc)) from None
        if not self.session.rays:
            raise DeviceError(f"{self.path / 'gaze.jsonl'}: no rays to replay")
        self.sensor_id, self.role = sensor_id, role
        self.realtime, self.loop = realtime, loop
        self.device_id = device_id or f"gaze:{self.path.name}"
        self._blank = np.zeros((*BLANK_PX, 3), np.uint8)
        self._blank.flags.writeable = False
        self._period_ns = 1e9 / self.session.frame_rate
        self._lap_ns = int(round(len(self.session.rays) * self._period_ns))
        self._t0_ns: int | None = None
        self._i = 0
        self._lap = 0
        self._open = False
        self._stamps: dict[int, int] = {}
        self._taken = -1
        self._cv = threading.Condition()

    def open(self) -> None:
        """Start (a reopen after a stall resumes where it was, on the same clock)."""
        self._open = True
        if self._t0_ns is not None:
            return
        self._t0_ns = time.monotonic_ns()
        logger.info("%s: %d rays at %.2f fps (%s)", self.device_id, len(self.session.rays), self.session.frame_rate,
                    "realtime" if self.realtime else "as fast as possible")

    def streams(self) -> list[StreamInfo]:
        return [StreamInfo(self.sensor_id, self.role, BLANK_PX[1], BLANK_PX[0],  # type: ignore[arg-type]
                           float(self.session.frame_rate), False)]

    def _seq(self) -> int:
        return self._lap * len(self.session.rays) + self._i

    def read(self, timeout_s: float = 1.0) -> list[Frame]:
        if not self._open:
            raise DeviceError(f"{self.device_id}: read before open")
        rays = self.session.rays
        if self._i >= len(rays):
            if not self.loop:
                raise EndOfStream(f"{self.path}: end of gaze session")
            self._i, self._lap = 0, self._lap + 1
        assert self._t0_ns is not None
        t_ns = self._t0_ns + self._lap * self._lap_ns + int(rays[self._i].t_ns - rays[0].t_ns)
        if not self.realtime:
            with self._cv:
                if not self._cv.wait_for(lambda: self._seq() - self._taken <= FAST_SLACK, timeout=timeout_s):
                    return []
        else:
            wait_s = (t_ns - time.monotonic_ns()) / 1e9
            if wait_s > timeout_s:
                time.sleep(max(timeout_s, 0.0))
                return []
            if wait_s > 0:
                time.sleep(wait_s)
        seq = self._seq()
        self._stamps[seq] = t_ns
        self._stamps.pop(seq - 4096, None)  # bounded: the pipeline is never that far behind
        self._i += 1
        return [Frame(self.sensor_id, seq, t_ns, self._blank, None, None, t_ns - self._t0_ns)]

    def ray(self, seq: int) -> GazeRay | None:
        """The recorded ray of frame ``seq``, stamped with that frame's time (None if unknown)."""
        t_ns = self._stamps.get(seq)
        if t_ns is None:
            return None
        with self._cv:
            self._taken = max(self._taken, seq)
            self._cv.notify_all()
        r = self.session.rays[seq % len(self.session.rays)]
        return GazeRay(t_ns, r.origin_mm, r.direction, r.confidence, self.sensor_id, r.source, r.left_direction,
                       r.right_direction, r.head_direction, r.head_yaw_deg, r.reason)

    def close(self) -> None:
        self._open = False
