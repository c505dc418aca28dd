"""A webcam (or a video file / URL) through OpenCV's ``VideoCapture``, as a one-stream device.

Sources: an index (``0`` or ``"0"``), a device path (``/dev/video2``, or better the stable
``/dev/v4l/by-id/usb-...-video-index0`` link), a video file, or a URL (``rtsp://``...). Cameras
are asked for MJPG at the wanted resolution and fps; :meth:`WebcamDevice.streams` reports what
the driver actually granted. Frames are stamped with host ``time.monotonic_ns()`` right after
the grab returns (before decoding), which is as close to capture as OpenCV lets us get; the
driver's own buffer time goes into ``device_t_ns`` when it gives one.

``encoded=True`` (cameras delivering MJPG): V4L2 hands over each frame's JPEG undecoded
(``CAP_PROP_CONVERT_RGB`` off) and the frame carries it as an :class:`EncodedImage`, decoded by
the first stage that looks at it; a camera or driver that still decodes is used as it is.
"""

from __future__ import annotations

import logging
import os
import time
from pathlib import Path

import cv2
import numpy as np

from gazetable.core.encoded import EncodedImage
from gazetable.core.rig import SensorRole
from gazetable.core.types import Frame
from gazetable.drivers.base import Device, DeviceError, StreamInfo
from gazetable.drivers.session_format import EndOfStream

logger = logging.getLogger(__name__)


def _classify(source: int | str) -> tuple[str, int | str]:
    """('index' | 'device' | 'url' | 'file', the value OpenCV gets)."""
    if isinstance(source, int):
        return "index", source
    s = str(source).strip()
    if s.isdigit():
        return "index", int(s)
    if "://" in s:
        return "url", s
    if s.startswith("/dev/"):
        return "device", s
    return "file", s


class WebcamDevice(Device):
    """One colour stream from OpenCV.

    Args:
        source: index, device path, video file or URL.
        sensor_id: the rig sensor this camera is.
        role: the stream role (webcams are ``face_cam``).
        width, height, fps: what to ask a camera for (a file delivers what it holds).
        fourcc: the pixel format to request from a camera.
        realtime: pace a video file at its own fps (else as fast as it decodes).
        loop: restart a video file at its end instead of raising :class:`EndOfStream`.
        encoded: keep a camera's MJPG frames encoded until a stage looks at them (cameras only).
    """

    def __init__(self, source: int | str, *, sensor_id: str, role: SensorRole = "face_cam", width: int = 1280,
                 height: int = 720, fps: float = 30.0, fourcc: str = "MJPG", realtime: bool = True,
                 loop: bool = False, device_id: str | None = None, encoded: bool = False) -> None:
        self.kind, self.source = _classify(source)
        self.sensor_id = sensor_id
        self.role: SensorRole = role
        self.want = (int(width), int(height), float(fps))
        self.fourcc = fourcc
        self.realtime = realtime
        self.loop = loop
        self.device_id = device_id or f"webcam:{sensor_id}"
        self._cap: cv2.VideoCapture | None = None
        self._info: StreamInfo | None = None
        self._seq = 0
        self._next_due_ns = 0
        self._period_ns = int(1e9 / fps)
        self.encoded = encoded
        self._raw = False  # raw MJPG granted by the driver (checked on every frame too)
        self.granted_fourcc = ""  # the pixel format the camera granted (cameras, after open)

    def _describe(self) -> str:
        return f"{self.device_id} ({self.kind} {self.source!r})"

    def open(self) -> None:
        self.close()
        if self.kind == "file" and not Path(str(self.source)).is_file():
            raise DeviceError(f"{self._describe()}: video file does not exist")
        if self.kind == "device":
            p = Path(str(self.source))
            if not p.exists():
                raise DeviceError(f"{self._describe()}: no such device path (is the camera plugged in? "
                                  f"see /dev/v4l/by-id/)")
            if not os.access(p, os.R_OK):
                raise DeviceError(f"{self._describe()}: no permission to read {p} (user not in group 'video'?)")
        camera = self.kind in ("index", "device")
        src = str(Path(str(self.source)).resolve()) if self.kind == "device" else self.source
        cap = cv2.VideoCapture(src, cv2.CAP_V4L2 if camera else cv2.CAP_ANY)
        if not cap.isOpened():
            cap.release()
            raise DeviceError(f"{self._describe()}: OpenCV cannot open it")
        if camera:
            w, h, fps = self.want
            # order matters on V4L2: format first, then size, then rate
            cap.set(cv2.CAP_PROP_FOURCC, cv2.VideoWriter_fourcc(*self.fourcc))
            cap.set(cv2.CAP_PROP_FRAME_WIDTH, w)
            cap.set(cv2.CAP_PROP_FRAME_HEIGHT, h)
            cap.set(cv2.CAP_PROP_FPS, fps)
            cap.set(cv2.CAP_PROP_BUFFERSIZE, 1)  # latest frame, not a backlog
            if self.encoded and self.fourcc == "MJPG":
                self._raw = bool(cap.set(cv2.CAP_PROP_CONVERT_RGB, 0))
        got_w, got_h = int(cap.get(cv2.CAP_PROP_FRAME_WIDTH)), int(cap.get(cv2.CAP_PROP_FRAME_HEIGHT))
        got_fps = float(cap.get(cv2.CAP_PROP_FPS)) or self.want[2]
        if got_w <= 0 or got_h <= 0:
            cap.release()
            raise DeviceError(f"{self._describe()}: reports no frame size")
        if camera:
            code = int(cap.get(cv2.CAP_PROP_FOURCC))
            got_cc = "".join(chr((code >> 8 * i) & 0xFF) for i in range(4))
            self.granted_fourcc = got_cc
            if (got_w, got_h) != self.want[:2] or abs(got_fps - self.want[2]) > 0.5 or got_cc != self.fourcc:
                logger.warning("%s: asked %dx%d@%.0f %s, got %dx%d@%.1f %s", self._describe(), *self.want,
                               self.fourcc, got_w, got_h, got_fps, got_cc)
        self._cap = cap
        self._info = StreamInfo(self.sensor_id, self.role, got_w, got_h, got_fps, False)
        self._period_ns = int(1e9 / got_fps)
        self._next_due_ns = time.monotonic_ns()
        logger.info("%s: open, %dx%d @ %.1f fps", self._describe(), got_w, got_h, got_fps)

    def streams(self) -> list[StreamInfo]:
        if self._info is None:
            w, h, fps = self.want
            return [StreamInfo(self.sensor_id, self.role, w, h, fps, False)]
        return [self._info]

    def read(self, timeout_s: float = 1.0) -> list[Frame]:
        cap = self._cap
        if cap is None:
            raise DeviceError(f"{self._describe()}: read before open")
        if self.kind == "file" and self.realtime:
            wait_s = (self._next_due_ns - time.monotonic_ns()) / 1e9
            if wait_s > timeout_s:
                time.sleep(timeout_s)
                return []
            if wait_s > 0:
                time.sleep(wait_s)
        if not cap.grab():
            if self.kind == "file":
                if not self.loop:
                    raise EndOfStream(f"{self._describe()}: end of video after {self._seq} frames")
                cap.set(cv2.CAP_PROP_POS_FRAMES, 0)
                if not cap.grab():
                    raise EndOfStream(f"{self._describe()}: cannot restart video")
            else:
                raise DeviceError(f"{self._describe()}: grab failed (disconnected?)")
        t_ns = time.monotonic_ns()
        pos_ms = float(cap.get(cv2.CAP_PROP_POS_MSEC))
        ok, img = cap.retrieve()
        if not ok or img is None:
            raise DeviceError(f"{self._describe()}: frame {self._seq} could not be decoded")
        info = self._info
        if self._raw and info is not None and (img.ndim < 3 or img.shape[0] == 1) and img.size > 2 \
                and int(img.flat[0]) == 0xFF and int(img.flat[1]) == 0xD8:  # a JPEG's start-of-image
            self._next_due_ns = max(self._next_due_ns + self._period_ns, t_ns - self._period_ns)
            enc = EncodedImage(img.reshape(-1).copy(), (info.height, info.width, 3),
                               source=f"{self.sensor_id} frame {self._seq}")
            frame = Frame(self.sensor_id, self._seq, t_ns, enc, None, None, int(pos_ms * 1e6) if pos_ms > 0 else None)
            self._seq += 1
            return [frame]
        if img.ndim == 2:
            img = cv2.cvtColor(img, cv2.COLOR_GRAY2BGR)
        self._next_due_ns = max(self._next_due_ns + self._period_ns, t_ns - self._period_ns)
        frame = Frame(self.sensor_id, self._seq, t_ns, np.ascontiguousarray(img), None, None,
                      int(pos_ms * 1e6) if pos_ms > 0 or self.kind == "file" else None)
        self._seq += 1
        return [frame]

    def close(self) -> None:
        if self._cap is not None:
            self._cap.release()
            self._cap = None
