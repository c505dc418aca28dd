"""The one device interface every driver implements (webcam, oak, replay, twin, fault).

A device has one or more streams (sensors). ``read`` blocks until the device's next frame(s)
and returns one ``Frame`` per sensor that produced one; a disconnect raises
:class:`DeviceError` (the capture thread turns it into health state and reconnects).
"""

from __future__ import annotations

import abc
from dataclasses import dataclass

from gazetable.core.rig import SensorRole
from gazetable.core.types import Frame


class DeviceError(RuntimeError):
    """A device that cannot be opened or read; the message names the device (and sensor)."""


@dataclass(frozen=True, slots=True)
class StreamInfo:
    """What a stream actually delivers (after negotiation with the hardware)."""

    sensor_id: str
    role: SensorRole
    width: int
    height: int
    fps: float
    has_depth: bool = False


class Device(abc.ABC):
    """A source of per-sensor frames stamped with host-monotonic capture time (ns)."""

    device_id: str

    @abc.abstractmethod
    def open(self) -> None:
        """Open (or reopen after a failure). Raises :class:`DeviceError` naming the device."""

    @abc.abstractmethod
    def streams(self) -> list[StreamInfo]:
        """The streams this device delivers; valid after :meth:`open`."""

    @abc.abstractmethod
    def read(self, timeout_s: float = 1.0) -> list[Frame]:
        """The next frame(s); ``[]`` when nothing arrived within ``timeout_s``."""

    def source_drops(self) -> dict[str, int]:
        """Frames the device itself dropped so far, per sensor (e.g. a replay skipping overdue
        frames on a slow host); the capture thread adds them to the sensor's health drops."""
        return {}

    def held_by_consumer(self) -> bool:
        """Whether the last empty ``read`` was the consumer holding the device back (a replay
        paced by the pipeline, drivers/pace.py), not a device that failed to deliver: the
        capture thread's stall watchdog does not count that wait."""
        return False

    @abc.abstractmethod
    def close(self) -> None:
        """Release the device; safe to call twice or after a failed open."""

    def __enter__(self) -> "Device":
        self.open()
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()
