"""The twin table's serial event box: the box's side of the protocol, on one end of a pty pair.

The host's driver (``drivers/eventbox.py``) opens the other end, so every command and reply
crosses a real serial line. The box keeps its own millisecond counter, several seconds off the
host's clock and running a little fast or slow (offset and drift drawn per seed), and every
reply leaves 1-3 ms after the box stamped it (drawn per reply), as a microcontroller's UART and
USB polling make it. ``$FLASH,<dur_ms>`` lights the LED of every twin device at once
(:meth:`TwinDevice.flash`) and answers ``$LED,<box_ms>,<dur_ms>`` with the stamp of the moment
it went on; ``$PING`` is answered with ``$HB,<box_ms>``, and a heartbeat goes out every second.
"""

from __future__ import annotations

import logging
import threading
import time
from collections import Counter
from typing import Sequence

import numpy as np
import serial

from gazetable.drivers.eventbox import EventBoxError, encode_line, parse_line
from gazetable.drivers.twin.device import TwinDevice

logger = logging.getLogger(__name__)

CLOCK_OFFSET_S = (3.0, 9.0)
DRIFT_PPM = 100.0  # at most, either way
REPLY_JITTER_S = (0.001, 0.003)
MAX_FLASH_MS = 2000


class TwinEventBox:
    """Serves the box protocol on ``port`` (a pty path) for the twin devices ``twins``.

    Args:
        port: the box's end of the pty pair.
        twins: the twin devices whose LED the box lights.
        seed: draws the clock offset, the drift and the reply delays.
        heartbeat_s: period of the unsolicited ``$HB`` lines.
    """

    def __init__(self, port: str, *, twins: Sequence[TwinDevice], seed: int = 0, heartbeat_s: float = 1.0) -> None:
        if not twins:
            raise ValueError("the twin event box needs at least one twin device to flash")
        self.port = port
        self.twins = list(twins)
        self.heartbeat_s = heartbeat_s
        self._rng = np.random.default_rng(np.random.SeedSequence([int(seed), 0xB0C5]))
        self.clock_offset_ns = int(self._rng.uniform(*CLOCK_OFFSET_S) * 1e9)
        self.drift_ppm = float(self._rng.uniform(-DRIFT_PPM, DRIFT_PPM))
        self._epoch_ns = time.monotonic_ns()
        self.counts: Counter[str] = Counter()
        self._stop = threading.Event()
        self._serial: serial.SerialBase | None = None
        self._thread: threading.Thread | None = None

    def box_ms(self, host_ns: int) -> int:
        """The box's counter at host time ``host_ns``."""
        elapsed = (host_ns - self._epoch_ns) * (1.0 + self.drift_ppm * 1e-6)
        return int((elapsed + self.clock_offset_ns) // 1_000_000)

    def start(self) -> "TwinEventBox":
        self._serial = serial.serial_for_url(self.port, baudrate=115200, timeout=0.05)
        self._thread = threading.Thread(target=self._run, name="twin-eventbox", daemon=True)
        self._thread.start()
        logger.info("twin event box on %s: clock %+.3f s, drift %+.0f ppm", self.port,
                    self.clock_offset_ns / 1e9, self.drift_ppm)
        return self

    def stop(self) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=2.0)
        if self._serial is not None:
            self._serial.close()
            self._serial = None

    def _reply(self, kind: str, *fields: object) -> None:
        time.sleep(float(self._rng.uniform(*REPLY_JITTER_S)))
        assert self._serial is not None
        self._serial.write(encode_line(kind, *fields))
        self.counts[kind] += 1

    def _handle(self, line: bytes) -> None:
        try:
            fields = parse_line(line)
        except EventBoxError as exc:
            self.counts[exc.kind] += 1
            return
        if fields[0] == "PING":
            self._reply("HB", self.box_ms(time.monotonic_ns()))
        elif fields[0] == "FLASH" and len(fields) == 2 and fields[1].isdigit() and 0 < int(fields[1]) <= MAX_FLASH_MS:
            dur_ms = int(fields[1])
            on_ns = [twin.flash(dur_ms * 1_000_000) for twin in self.twins][0]
            self._reply("LED", self.box_ms(on_ns), dur_ms)
        else:
            self.counts["ignored"] += 1

    def _run(self) -> None:
        buf = b""
        next_hb = time.monotonic() + self.heartbeat_s
        assert self._serial is not None
        while not self._stop.is_set():
            try:
                chunk = self._serial.read(max(1, self._serial.in_waiting))
                if time.monotonic() >= next_hb:
                    next_hb += self.heartbeat_s
                    self._reply("HB", self.box_ms(time.monotonic_ns()))
                buf += chunk
                *lines, buf = buf.split(b"\n")
                if len(buf) > 512:  # no newline in sight: not a command
                    buf = b""
                    self.counts["too_long"] += 1
                for line in lines:
                    self._handle(line)
            except (serial.SerialException, OSError) as exc:
                logger.warning("twin event box %s: %s; stopped", self.port, exc)
                return
