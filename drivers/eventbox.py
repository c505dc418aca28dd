"""The serial event box: buttons / foot pedal for trial markers, an LED for the sync flash.

Protocol (ASCII lines, NMEA style; README "Serial event box"): ``$<TYPE>,<f1>,...*<CS>\\n``
where CS is the XOR of every byte between ``$`` and ``*`` as two hex digits. Box -> host:
``$BTN,<button>,<box_ms>`` (a press), ``$LED,<box_ms>,<dur_ms>`` (the LED went on),
``$HB,<box_ms>[,<id>]`` (heartbeat, once a second, or the answer to a ping). Host -> box:
``$FLASH,<dur_ms>`` (flash now), ``$PING[,<id>]`` (a box may echo the id in its ``$HB``). ``box_ms`` is the box's own millisecond counter; it is mapped to host time with
the smallest seen (arrival - box time), because transport only ever adds delay.
"""

from __future__ import annotations

import logging
import threading
import time
from collections import Counter
from dataclasses import dataclass
from typing import Callable, Mapping

import serial

from gazetable.core.types import Marker, MarkerKind, SensorHealth

logger = logging.getLogger(__name__)

DEFAULT_BUTTONS: Mapping[int, MarkerKind] = {1: "trial_start", 2: "prompt", 3: "reward",
                                             4: "trial_end"}
MAX_LINE = 128


class EventBoxError(ValueError):
    """A line that breaks the protocol; ``kind`` says how (for counting)."""

    def __init__(self, kind: str, message: str) -> None:
        super().__init__(message)
        self.kind = kind


def checksum(body: bytes) -> int:
    """XOR of all bytes of ``body`` (the part between ``$`` and ``*``)."""
    cs = 0
    for b in body:  # at most MAX_LINE bytes per line, a few lines per second
        cs ^= b
    return cs


def encode_line(kind: str, *fields: object) -> bytes:
    """One protocol line, checksum and newline included."""
    body = ",".join([kind, *(str(f) for f in fields)]).encode("ascii")
    return b"$" + body + b"*" + f"{checksum(body):02X}".encode("ascii") + b"\n"


def parse_line(line: bytes) -> list[str]:
    """The fields of a valid line (type first); :class:`EventBoxError` otherwise."""
    line = line.strip(b"\r\n ")
    if len(line) > MAX_LINE:
        raise EventBoxError("too_long", f"line of {len(line)} bytes > {MAX_LINE}")
    if not line.startswith(b"$") or line.count(b"*") != 1:
        raise EventBoxError("bad_format", f"not $...*CS: {line[:40]!r}")
    body, _, cs_txt = line[1:].partition(b"*")
    try:
        cs = int(cs_txt, 16) if len(cs_txt) == 2 else -1
    except ValueError:
        cs = -1
    if cs != checksum(body):
        raise EventBoxError("bad_checksum", f"checksum {cs_txt!r} wrong for {body[:40]!r}")
    try:
        return body.decode("ascii").split(",")
    except UnicodeDecodeError as exc:
        raise EventBoxError("bad_format", f"not ASCII: {exc}") from exc


def _int_field(fields: list[str], i: int, name: str) -> int:
    try:
        v = int(fields[i])
    except (IndexError, ValueError) as exc:
        raise EventBoxError("bad_field", f"${fields[0]}: field {name} missing or not an "
                                         f"integer in {fields!r}") from exc
    if v < 0:
        raise EventBoxError("bad_field", f"${fields[0]}: field {name} negative: {v}")
    return v


@dataclass(slots=True)
class _Clock:
    """Box milliseconds -> host monotonic ns, from the minimum observed transport delay."""

    offset_ns: int | None = None
    last_box_ms: int = -1

    def observe(self, box_ms: int, rx_ns: int) -> None:
        if box_ms < self.last_box_ms:  # the box restarted: its counter began again
            logger.info("event box clock restarted (%s ms < %s ms)", box_ms, self.last_box_ms)
            self.offset_ns = None
        self.last_box_ms = box_ms
        off = rx_ns - box_ms * 1_000_000
        self.offset_ns = off if self.offset_ns is None else min(self.offset_ns, off)

    def host_ns(self, box_ms: int) -> int:
        assert self.offset_ns is not None
        return box_ms * 1_000_000 + self.offset_ns


class EventBoxParser:
    """Turns lines into markers; bad lines are counted by kind and logged once per kind.

    ``on_line`` (optional) gets every valid line's fields and arrival time (ns): the sync
    measurement pairs the box's own times with the host's send and arrival times.
    """

    def __init__(self, *, buttons: Mapping[int, MarkerKind] = DEFAULT_BUTTONS,
                 on_line: Callable[[list[str], int], object] | None = None) -> None:
        self.buttons = dict(buttons)
        self.on_line = on_line
        self.clock = _Clock()
        self.counts: Counter[str] = Counter()
        self._logged: set[str] = set()
        self.last_heartbeat_ns: int | None = None

    def feed(self, line: bytes, *, rx_ns: int) -> Marker | None:
        """One received line -> a marker (button, LED), or None (heartbeat, bad line)."""
        try:
            fields = parse_line(line)
            kind = fields[0]
            if self.on_line is not None and kind in ("HB", "BTN", "LED"):
                try:
                    self.on_line(fields, rx_ns)
                except Exception:  # a listener's bug must not stop the reader
                    logger.exception("event box line listener failed on %s", fields)
            if kind == "HB":
                self.clock.observe(_int_field(fields, 1, "box_ms"), rx_ns)
                self.last_heartbeat_ns = rx_ns
                self.counts["heartbeat"] += 1
                return None
            if kind == "BTN":
                button = _int_field(fields, 1, "button")
                box_ms = _int_field(fields, 2, "box_ms")
                if button not in self.buttons:
                    raise EventBoxError("bad_field", f"$BTN: button {button} not in "
                                                     f"{sorted(self.buttons)}")
                self.clock.observe(box_ms, rx_ns)
                self.counts["button"] += 1
                return Marker(self.clock.host_ns(box_ms), self.buttons[button], "event_box",
                              f"button {button}")
            if kind == "LED":
                box_ms = _int_field(fields, 1, "box_ms")
                dur_ms = _int_field(fields, 2, "dur_ms")
                self.clock.observe(box_ms, rx_ns)
                self.counts["flash"] += 1
                return Marker(self.clock.host_ns(box_ms), "sync_flash", "event_box",
                              f"dur_ms={dur_ms}")
            raise EventBoxError("unknown_type", f"unknown line type ${kind}")
        except EventBoxError as exc:
            self.counts[exc.kind] += 1
            if exc.kind not in self._logged:
                self._logged.add(exc.kind)
                logger.warning("event box: ignored line (%s): %s; further ones only counted",
                               exc.kind, exc)
            return None


class EventBox:
    """Reads the box on its own thread, hands markers to ``on_marker``, reconnects.

    ``url`` is anything ``serial.serial_for_url`` opens: ``/dev/ttyACM0``, ``loop://``, a pty.
    ``on_line``: see :class:`EventBoxParser` (called on the reader thread).
    """

    def __init__(self, url: str, *, on_marker: Callable[[Marker], object],
                 baudrate: int = 115200, buttons: Mapping[int, MarkerKind] = DEFAULT_BUTTONS,
                 backoff_max_s: float = 1.0, heartbeat_timeout_s: float = 3.0,
                 on_line: Callable[[list[str], int], object] | None = None) -> None:
        self.url = url
        self.baudrate = baudrate
        self.parser = EventBoxParser(buttons=buttons, on_line=on_line)
        self._on_marker = on_marker
        self._backoff_max_s = backoff_max_s
        self._hb_timeout_ns = int(heartbeat_timeout_s * 1e9)
        self._port: serial.SerialBase | None = None
        self._write_lock = threading.Lock()
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self.reconnects = 0
        self._connected = threading.Event()
        self._last_error = ""

    def start(self) -> "EventBox":
        self._thread = threading.Thread(target=self._run, name=f"eventbox:{self.url}",
                                        daemon=True)
        self._thread.start()
        return self

    def wait_connected(self, timeout_s: float = 5.0) -> bool:
        return self._connected.wait(timeout_s)

    def stop(self) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=5)
        self._close_port()

    def __enter__(self) -> "EventBox":
        return self.start()

    def __exit__(self, *exc: object) -> None:
        self.stop()

    def send(self, kind: str, *fields: object) -> bool:
        """Send one command line; False (and logged) while disconnected."""
        with self._write_lock:
            port = self._port
            if port is None:
                logger.warning("event box %s: not connected, dropped $%s", self.url, kind)
                return False
            try:
                port.write(encode_line(kind, *fields))
                port.flush()
                return True
            except (serial.SerialException, OSError) as exc:
                logger.warning("event box %s: write failed: %s", self.url, exc)
                return False

    def flash(self, *, duration_ms: int = 100) -> bool:
        """Ask the box to flash its LED; the box answers with ``$LED`` when it did."""
        return self.send("FLASH", int(duration_ms))

    def _close_port(self) -> None:
        with self._write_lock:
            port, self._port = self._port, None
        self._connected.clear()
        if port is not None:
            try:
                port.close()
            except (serial.SerialException, OSError):
                pass

    def _run(self) -> None:
        backoff = 0.05
        ever = False
        while not self._stop.is_set():
            try:
                port = serial.serial_for_url(self.url, baudrate=self.baudrate, timeout=0.1)
            except (serial.SerialException, OSError, ValueError) as exc:
                if self._last_error != str(exc):
                    logger.warning("event box %s: cannot open: %s", self.url, exc)
                    self._last_error = str(exc)
                self._stop.wait(backoff)
                backoff = min(backoff * 2, self._backoff_max_s)
                continue
            if ever:
                self.reconnects += 1
                logger.info("event box %s: reconnected (%s)", self.url, self.reconnects)
            ever, backoff, self._last_error = True, 0.05, ""
            with self._write_lock:
                self._port = port
            self._connected.set()
            self._read_until_error(port)
            self._close_port()

    def _read_until_error(self, port: serial.SerialBase) -> None:
        buf = b""
        discarding = False  # inside an overlong line already counted: drop up to its newline
        while not self._stop.is_set():
            try:
                chunk = port.read(max(1, port.in_waiting))
            except (serial.SerialException, OSError, TypeError) as exc:
                logger.warning("event box %s: lost: %s", self.url, exc)
                self._last_error = str(exc)
                return
            if not chunk:
                continue
            rx_ns = time.monotonic_ns()
            buf += chunk
            *lines, buf = buf.split(b"\n")
            if discarding:  # the overlong line's tail is not another bad line
                if lines:
                    lines.pop(0)
                    discarding = False
                else:
                    buf = b""
            if len(buf) > 4 * MAX_LINE:  # a box sending no newlines: drop, count once
                self.parser.feed(buf, rx_ns=rx_ns)
                buf, discarding = b"", True
            for line in lines:
                marker = self.parser.feed(line, rx_ns=rx_ns)
                if marker is not None:
                    try:
                        self._on_marker(marker)
                    except Exception as exc:  # a receiver bug must not stop the reader
                        logger.exception("event box marker callback failed: %s", exc)

    def health(self) -> SensorHealth:
        """The box as a sensor: ok with recent heartbeats, stalled without, lost if closed."""
        now = time.monotonic_ns()
        hb = self.parser.last_heartbeat_ns
        age_s = (now - hb) / 1e9 if hb is not None else float("inf")
        if not self._connected.is_set():
            state = "lost"
        elif hb is None or now - hb > self._hb_timeout_ns:
            state = "stalled"
        else:
            state = "ok"
        bad = sum(v for k, v in self.parser.counts.items()
                  if k not in ("heartbeat", "button", "flash"))
        return SensorHealth("event_box", state, 0.0, 0, self.reconnects,
                            age_s if age_s != float("inf") else -1.0, bad, self._last_error, now)
