"""A Luxonis OAK (depthai v3) as a one-stream device: colour plus stereo depth aligned to colour.

The device pipeline is colour camera (CAM_A) + left/right mono (CAM_B/CAM_C) -> StereoDepth
aligned to CAM_A at the colour size -> Sync (colour and depth of one exposure) -> one host
queue. Frames get host-monotonic stamps by mapping the device clock onto the host clock with
:class:`DeviceClockMap` (depthai's own time-synced stamps feed it, the arrival time bounds it).
Intrinsics come from the device's calibration (:func:`camera_model_from_calibration`).

Without a device, ``open`` fails after ``DEPTHAI_SEARCH_TIMEOUT`` ms with an error naming the
mxid; the capture thread then retries with its normal backoff. depthai is imported lazily and
only after forcing telemetry off and defaulting to the USB protocol (no network discovery).
"""

from __future__ import annotations

import collections
import logging
import os
import time
from datetime import timedelta
from typing import Any

import numpy as np

from gazetable.core.camera import CameraModel
from gazetable.core.rig import SensorRole
from gazetable.core.types import Frame
from gazetable.drivers.base import Device, DeviceError, StreamInfo

logger = logging.getLogger(__name__)

_DEFAULT_SEARCH_TIMEOUT_MS = 3000
STILL_FPS = 2.0  # calibration stills: a slow second colour output, newest kept


def import_depthai() -> Any:
    """depthai, imported with telemetry off and USB-only discovery (never broadcast)."""
    os.environ["DEPTHAI_PROTOCOL"] = "usb"
    os.environ["DEPTHAI_TELEMETRY"] = "0"
    os.environ.setdefault("DEPTHAI_SEARCH_TIMEOUT", str(_DEFAULT_SEARCH_TIMEOUT_MS))
    import depthai  # noqa: PLC0415  (lazy: the environment above must come first)

    return depthai


class DeviceClockMap:
    """Maps a device clock (ns) onto the host monotonic clock (ns).

    Each sample pairs a device stamp with a host time for the same frame that can only be late
    (transport, queueing), never early; so the best offset is the smallest ``host - device``
    over a sliding window (a lower envelope, robust to latency spikes). A device clock that
    goes backwards (device reboot) resets the window. Mapped times never run backwards.
    """

    def __init__(self, *, window: int = 300) -> None:
        if window < 1:
            raise ValueError(f"window must be >= 1, got {window}")
        self.window = window
        self._n = 0
        self._minq: collections.deque[tuple[int, int]] = collections.deque()  # (sample no, offset) ascending
        self._last_device_ns: int | None = None
        self._last_mapped_ns: int | None = None
        self.resets = 0

    def update(self, device_ns: int, host_ns: int) -> None:
        """Add one (device stamp, host time of the same frame) sample."""
        if self._last_device_ns is not None and device_ns < self._last_device_ns:
            logger.warning("device clock went back by %.3f s; resetting the clock map",
                           (self._last_device_ns - device_ns) / 1e9)
            self._minq.clear()
            self._last_mapped_ns = None
            self.resets += 1
        self._last_device_ns = device_ns
        off = int(host_ns) - int(device_ns)
        while self._minq and self._minq[-1][1] >= off:
            self._minq.pop()
        self._minq.append((self._n, off))
        while self._minq[0][0] <= self._n - self.window:
            self._minq.popleft()
        self._n += 1

    @property
    def offset_ns(self) -> int:
        if not self._minq:
            raise ValueError("DeviceClockMap has no samples yet")
        return self._minq[0][1]

    def to_host(self, device_ns: int, *, not_after_ns: int | None = None) -> int:
        """Host time of a device stamp; clamped to ``not_after_ns`` (e.g. arrival) and monotonic."""
        t = int(device_ns) + self.offset_ns
        if not_after_ns is not None:
            t = min(t, int(not_after_ns))
        if self._last_mapped_ns is not None and t <= self._last_mapped_ns:
            t = self._last_mapped_ns + 1
        self._last_mapped_ns = t
        return t


def camera_model_from_calibration(calib: Any, *, socket: str = "CAM_A", width: int, height: int,
                                  undistorted: bool = False) -> CameraModel:
    """A :class:`CameraModel` for one camera of a ``dai.CalibrationHandler`` at an output size.

    ``undistorted`` gives zero distortion (for an output the device undistorts itself). The
    model keeps OpenCV's first five coefficients; larger rational terms are reported.
    """
    dai = import_depthai()
    try:
        sock = getattr(dai.CameraBoardSocket, socket)
    except AttributeError:
        raise ValueError(f"unknown camera socket {socket!r} (CAM_A, CAM_B, CAM_C, ...)") from None
    if not calib.hasCameraCalibration(sock):
        raise DeviceError(f"calibration has no data for camera {socket}")
    model = calib.getDistortionModel(sock)
    if model != dai.CameraModel.Perspective:
        raise DeviceError(f"camera {socket}: distortion model {model} is not supported (Perspective only)")
    K = np.asarray(calib.getCameraIntrinsics(sock, width, height), dtype=np.float64)
    coeffs = [float(c) for c in calib.getDistortionCoefficients(sock)]
    dist = tuple((coeffs + [0.0] * 5)[:5]) if not undistorted else (0.0,) * 5
    if not undistorted and any(abs(c) > 1e-3 for c in coeffs[5:8]):
        logger.warning("camera %s: rational distortion terms %s ignored (the camera model keeps 5)",
                       socket, coeffs[5:8])
    return CameraModel(int(width), int(height), float(K[0, 0]), float(K[1, 1]), float(K[0, 2]), float(K[1, 2]), dist)


def _ns(td: timedelta) -> int:
    return (td.days * 86_400 + td.seconds) * 1_000_000_000 + td.microseconds * 1000


class OakDevice(Device):
    """One OAK: a colour stream with aligned depth (uint16 mm, 0 invalid).

    Args:
        mxid: the device id to open (``None``: the first one found; a rig should always name it).
        sensor_id: the rig sensor this OAK is.
        role: ``child_depth`` or ``table_depth``.
        width, height, fps: colour and depth output size and rate.
        undistort: let the device undistort the colour output, so colour and depth share one
            pinhole model (reported with zero distortion).
    """

    def __init__(self, mxid: str | None, *, sensor_id: str, role: SensorRole = "child_depth", width: int = 640,
                 height: int = 400, fps: float = 30.0, undistort: bool = True, device_id: str | None = None) -> None:
        if width % 16 or height % 8:
            raise ValueError(f"OAK {sensor_id}: {width}x{height} must be a multiple of 16x8 for stereo alignment")
        self.mxid = mxid
        self.sensor_id = sensor_id
        self.role: SensorRole = role
        self.size = (int(width), int(height))
        self.fps = float(fps)
        self.undistort = undistort
        self.device_id = device_id or f"oak:{sensor_id}"
        self._device: Any = None
        self._pipeline: Any = None
        self._queue: Any = None
        self._clock = DeviceClockMap()
        self._seq = 0
        self.camera: CameraModel | None = None
        self._still_size: tuple[int, int] | None = None
        self._still_queue: Any = None
        self.still_camera: CameraModel | None = None

    def _name(self) -> str:
        return f"OAK {self.mxid or '(first found)'} for {self.sensor_id}"

    def _connect(self, dai: Any) -> Any:
        timeout_ms = int(os.environ.get("DEPTHAI_SEARCH_TIMEOUT", _DEFAULT_SEARCH_TIMEOUT_MS))
        try:
            return dai.Device(dai.DeviceInfo(self.mxid)) if self.mxid else dai.Device()
        except RuntimeError as e:
            raise DeviceError(f"{self._name()}: not found within {timeout_ms} ms "
                              f"(DEPTHAI_SEARCH_TIMEOUT; is it plugged in, and is the mxid right?): {e}") from None

    def open(self) -> None:
        self.close()
        dai = import_depthai()
        device = self._connect(dai)
        try:
            w, h = self.size
            p = dai.Pipeline(device)
            cam = p.create(dai.node.Camera).build(dai.CameraBoardSocket.CAM_A, sensorFps=self.fps)
            rgb = cam.requestOutput((w, h), dai.ImgFrame.Type.BGR888i, fps=self.fps,
                                    enableUndistortion=self.undistort)
            if self._still_size is not None:  # calibration stills: the same sensor crop, less downscaling
                still = cam.requestOutput(self._still_size, dai.ImgFrame.Type.BGR888i, fps=STILL_FPS,
                                          enableUndistortion=self.undistort)
                self._still_queue = still.createOutputQueue(maxSize=1, blocking=False)
            left = p.create(dai.node.Camera).build(dai.CameraBoardSocket.CAM_B, sensorFps=self.fps)
            right = p.create(dai.node.Camera).build(dai.CameraBoardSocket.CAM_C, sensorFps=self.fps)
            stereo = p.create(dai.node.StereoDepth).build(left.requestOutput((w, h), fps=self.fps),
                                                          right.requestOutput((w, h), fps=self.fps),
                                                          presetMode=dai.node.StereoDepth.PresetMode.DEFAULT)
            stereo.setLeftRightCheck(True)  # needed for alignment to another camera
            stereo.setDepthAlign(dai.CameraBoardSocket.CAM_A)
            stereo.setOutputSize(w, h)
            sync = p.create(dai.node.Sync)
            sync.setSyncThreshold(timedelta(seconds=0.5 / self.fps))
            rgb.link(sync.inputs["rgb"])
            stereo.depth.link(sync.inputs["depth"])
            self._queue = sync.out.createOutputQueue(maxSize=4, blocking=False)
            self.camera = camera_model_from_calibration(device.readCalibration(), socket="CAM_A", width=w,
                                                        height=h, undistorted=self.undistort)
            if self._still_size is not None:
                self.still_camera = camera_model_from_calibration(device.readCalibration(), socket="CAM_A",
                                                                  width=self._still_size[0],
                                                                  height=self._still_size[1],
                                                                  undistorted=self.undistort)
            p.start()
        except RuntimeError as e:
            device.close()
            raise DeviceError(f"{self._name()}: pipeline failed to start: {e}") from None
        self._device, self._pipeline = device, p
        self._clock = DeviceClockMap()
        logger.info("%s: open (%s), %dx%d @ %.0f fps%s", self._name(), device.getDeviceId(), w, h, self.fps,
                    f", stills {self._still_size[0]}x{self._still_size[1]}" if self._still_size else "")

    def streams(self) -> list[StreamInfo]:
        return [StreamInfo(self.sensor_id, self.role, self.size[0], self.size[1], self.fps, True)]

    def enable_stills(self, width: int, height: int) -> None:
        """Before ``open``: also stream colour at ``width`` x ``height`` (a few fps) for calibration stills.

        The still must have the stream's aspect, so both are the same crop of the sensor (the same
        field of view) and the stream's intrinsics follow from the still's by scaling K.
        """
        w, h = self.size
        if abs((width / height) / (w / h) - 1.0) > 2e-3:
            raise ValueError(f"{self._name()}: still {width}x{height} does not have the stream's aspect ({w}x{h})")
        self._still_size = (int(width), int(height))

    def capture_still(self, timeout_s: float = 2.0) -> np.ndarray:
        """One colour still (BGR, the ``enable_stills`` size) exposed after this call."""
        if self._still_queue is None:
            raise DeviceError(f"{self._name()}: no still output (enable_stills before open)")
        try:
            self._still_queue.tryGetAll()  # drop stills exposed before the board was held still
            msg = self._still_queue.get(timedelta(seconds=timeout_s))
        except RuntimeError as e:
            raise DeviceError(f"{self._name()}: {e}") from None
        if isinstance(msg, tuple):
            msg = msg[0]
        if msg is None:
            raise DeviceError(f"{self._name()}: no still within {timeout_s:.1f} s")
        img = np.ascontiguousarray(msg.getCvFrame())
        if (img.shape[1], img.shape[0]) != self._still_size:
            raise DeviceError(f"{self._name()}: still came at {img.shape[1]}x{img.shape[0]}, "
                              f"asked for {self._still_size[0]}x{self._still_size[1]}")
        return img

    def read(self, timeout_s: float = 1.0) -> list[Frame]:
        if self._queue is None:
            raise DeviceError(f"{self._name()}: read before open")
        try:
            running = self._pipeline.isRunning()
            msg = self._queue.get(timedelta(seconds=timeout_s)) if running else None
        except RuntimeError as e:  # XLink errors on unplug
            raise DeviceError(f"{self._name()}: {e}") from None
        if not running:
            raise DeviceError(f"{self._name()}: pipeline stopped (disconnected?)")
        if isinstance(msg, tuple):  # some bindings return (message, timed_out)
            msg = msg[0]
        if msg is None:
            return []
        arrival_ns = time.monotonic_ns()
        rgb, depth = msg["rgb"], msg["depth"]
        device_ns = _ns(rgb.getTimestampDevice())
        synced_ns = _ns(rgb.getTimestamp())  # depthai's host-synced steady clock (= CLOCK_MONOTONIC)
        self._clock.update(device_ns, synced_ns if synced_ns > 0 else arrival_ns)
        t_ns = self._clock.to_host(device_ns, not_after_ns=arrival_ns)
        img = np.ascontiguousarray(rgb.getCvFrame())
        d = np.ascontiguousarray(depth.getFrame()).astype(np.uint16, copy=False)
        frame = Frame(self.sensor_id, self._seq, t_ns, img, d, None, device_ns)
        self._seq += 1
        return [frame]

    def close(self) -> None:
        for obj, name in ((self._pipeline, "stop"), (self._device, "close")):
            if obj is not None:
                try:
                    getattr(obj, name)()
                except RuntimeError as e:  # already gone after an unplug
                    logger.debug("%s: %s failed: %s", self._name(), name, e)
        self._pipeline = self._device = self._queue = self._still_queue = None
