"""The twin table's serial event box: a process of its own serving the box's side of the protocol
on one end of a pty pair (``python -m gazetable.drivers.twin.eventbox --port P --board F``).

The host's driver (``drivers/eventbox.py``) opens the other end, so every command and reply
crosses a real serial line, and the box, like a real one, has its own CPU (its timing does not
wait for the host process's interpreter lock). It keeps its own millisecond counter, several
seconds off the host's clock and running a little fast or slow (offset and drift drawn per
seed), and every reply leaves 1-3 ms after the box stamped it (drawn per reply), as a
microcontroller's UART and USB polling make it. ``$FLASH,<dur_ms>`` lights the LED: the box
writes the flash's host interval into a :class:`FlashBoard` (a small shared file the twin
devices read before each render) one millisecond ahead, waits for that instant, and answers
``$LED,<box_ms>,<dur_ms>`` stamped with it; ``$PING[,<id>]`` is answered with ``$HB,<box_ms>[,<id>]``
stamped when it was read, and a heartbeat goes out every second.
"""

from __future__ import annotations

import argparse
import logging
import mmap
import signal
import struct
import threading
import time
from collections import Counter
from pathlib import Path

import numpy as np
import serial

from gazetable.drivers.eventbox import EventBoxError, encode_line, parse_line

logger = logging.getLogger(__name__)

CLOCK_OFFSET_S = (3.0, 9.0)
DRIFT_PPM = 100.0  # at most, either way
REPLY_JITTER_S = (0.001, 0.003)
MAX_FLASH_MS = 2000
LEAD_NS = 1_000_000  # a flash's interval is on the board this long before it begins
READY = "twin event box ready"
_SLOT = struct.Struct("<qq")  # on ns, duration ns (host monotonic clock)
_COUNT = struct.Struct("<q")


class FlashBoard:
    """Flash intervals shared between the box process (writes) and the twin devices (read).

    A file of a count and ``slots`` (on, duration) pairs; a slot is written before the count
    that makes it visible, so a reader never sees half a flash.
    """

    def __init__(self, path: Path, *, slots: int = 4096, create: bool = False) -> None:
        self.path = Path(path)
        self.slots = slots
        size = _COUNT.size + slots * _SLOT.size
        if create:
            self.path.write_bytes(b"\0" * size)
        with open(self.path, "r+b") as f:
            self._map = mmap.mmap(f.fileno(), size)

    def count(self) -> int:
        return _COUNT.unpack_from(self._map, 0)[0]

    def append(self, on_ns: int, duration_ns: int) -> None:
        n = self.count()
        if n >= self.slots:
            raise OverflowError(f"{self.path}: flash board full ({self.slots} flashes)")
        _SLOT.pack_into(self._map, _COUNT.size + n * _SLOT.size, int(on_ns), int(duration_ns))
        _COUNT.pack_into(self._map, 0, n + 1)

    def since(self, k: int) -> list[tuple[int, int]]:
        """The flashes from the ``k``-th on."""
        return [_SLOT.unpack_from(self._map, _COUNT.size + i * _SLOT.size) for i in range(k, self.count())]

    def close(self) -> None:
        self._map.close()


class TwinEventBox:
    """Serves the box protocol on ``port`` (a pty path), lighting the LED through ``board``."""

    def __init__(self, port: str, *, board: FlashBoard, seed: int = 0, heartbeat_s: float = 1.0) -> None:
        self.port = port
        self.board = board
        self.heartbeat_s = heartbeat_s
        self._rng = np.random.default_rng(np.random.SeedSequence([int(seed), 0xB0C5]))
        self.clock_offset_ns = int(self._rng.uniform(*CLOCK_OFFSET_S) * 1e9)
        self.drift_ppm = float(self._rng.uniform(-DRIFT_PPM, DRIFT_PPM))
        self._epoch_ns = time.monotonic_ns()
        self.counts: Counter[str] = Counter()
        self.stop = threading.Event()

    def box_ms(self, host_ns: int) -> int:
        """The box's counter at host time ``host_ns``."""
        elapsed = (host_ns - self._epoch_ns) * (1.0 + self.drift_ppm * 1e-6)
        return int((elapsed + self.clock_offset_ns) // 1_000_000)

    def _reply(self, port: serial.SerialBase, kind: str, *fields: object) -> None:
        time.sleep(float(self._rng.uniform(*REPLY_JITTER_S)))
        port.write(encode_line(kind, *fields))
        self.counts[kind] += 1

    def _handle(self, port: serial.SerialBase, line: bytes) -> None:
        read_ns = time.monotonic_ns()
        try:
            fields = parse_line(line)
        except EventBoxError as exc:
            self.counts[exc.kind] += 1
            return
        if fields[0] == "PING":  # an id (optional) is echoed, so the host can tell the answer from a heartbeat
            self._reply(port, "HB", self.box_ms(read_ns), *fields[1:2])
        elif fields[0] == "FLASH" and len(fields) == 2 and fields[1].isdigit() and 0 < int(fields[1]) <= MAX_FLASH_MS:
            dur_ms = int(fields[1])
            on_ns = read_ns + LEAD_NS
            self.board.append(on_ns, dur_ms * 1_000_000)
            time.sleep(max(0.0, (on_ns - time.monotonic_ns()) / 1e9))
            self._reply(port, "LED", self.box_ms(on_ns), dur_ms)
        else:
            self.counts["ignored"] += 1

    def serve(self) -> None:
        """Until :attr:`stop` is set or the line goes away."""
        port = serial.serial_for_url(self.port, baudrate=115200, timeout=0.05)
        logger.info("twin event box on %s: clock %+.3f s, drift %+.0f ppm", self.port, self.clock_offset_ns / 1e9,
                    self.drift_ppm)
        print(READY, flush=True)  # the host waits for this before it talks to the box
        buf = b""
        next_hb = time.monotonic() + self.heartbeat_s
        try:
            while not self.stop.is_set():
                chunk = port.read(max(1, port.in_waiting))
                if time.monotonic() >= next_hb:
                    next_hb += self.heartbeat_s
                    self._reply(port, "HB", self.box_ms(time.monotonic_ns()))
                *lines, buf = (buf + chunk).split(b"\n")
                if len(buf) > 512:  # no newline in sight: not a command
                    buf = b""
                    self.counts["too_long"] += 1
                for line in lines:
                    self._handle(port, line)
        except (serial.SerialException, OSError) as exc:
            logger.warning("twin event box %s: %s; stopped", self.port, exc)
        finally:
            port.close()


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description="The twin's emulated event box on a pty.")
    ap.add_argument("--port", required=True, help="the box's end of the pty pair")
    ap.add_argument("--board", required=True, type=Path, help="the flash board file the twin devices read")
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(levelname)s %(name)s: %(message)s")
    box = TwinEventBox(args.port, board=FlashBoard(args.board), seed=args.seed)
    signal.signal(signal.SIGTERM, lambda *_: box.stop.set())
    box.serve()


if __name__ == "__main__":
    main()
