"""Commands to the event box for the sync measurement, each reply paired with its send time.

Runs over the service's own driver (:class:`~gazetable.drivers.eventbox.EventBox`): a ping
(``$PING`` -> ``$HB``) gives one :class:`PingSample` of the box's clock, a flash (``$FLASH`` ->
``$LED``) the box's stamp of the moment its LED went on. A box that does not answer is a
:class:`~gazetable.calibration.errors.CalibrationError` that says what to check.
"""

from __future__ import annotations

import logging
import threading
import time
from dataclasses import dataclass

from gazetable.calibration.errors import CalibrationError
from gazetable.drivers.eventbox import EventBox
from gazetable.drivers.eventbox_clock import PingSample

logger = logging.getLogger(__name__)

REPLY_TIMEOUT_S = 2.0


@dataclass(frozen=True, slots=True)
class FlashReply:
    """One commanded flash: host send time, the box's onset stamp, its on-time."""

    sent_ns: int
    received_ns: int
    box_ms: int
    duration_ms: int


class BoxLink:
    """The event box at ``url`` opened for request/reply exchanges (a context manager)."""

    def __init__(self, url: str, *, baudrate: int = 115200, reply_timeout_s: float = REPLY_TIMEOUT_S) -> None:
        self.url = url
        self.reply_timeout_s = reply_timeout_s
        self._cv = threading.Condition()
        self._lines: list[tuple[list[str], int]] = []
        self._box = EventBox(url, on_marker=lambda _m: None, baudrate=baudrate, on_line=self._on_line)
        self._pings = 0
        self.echoes_tags = False  # the box answers $PING,<id> with $HB,<box_ms>,<id>

    def _on_line(self, fields: list[str], rx_ns: int) -> None:
        with self._cv:
            self._lines.append((fields, rx_ns))
            self._cv.notify_all()

    def __enter__(self) -> "BoxLink":
        self._box.start()
        if not self._box.wait_connected(self.reply_timeout_s):
            self._box.stop()
            raise CalibrationError(f"event box {self.url}: cannot open the port",
                                   todo="check the cable and `gazetable devices` (serial ports); the user needs "
                                        "group dialout")
        return self

    def __exit__(self, *exc: object) -> None:
        self._box.stop()

    def _request(self, reply: str, kind: str, *fields: object, tag: str = "") -> tuple[int, list[str], int]:
        """Send a command and wait for its answer: with ``tag``, the ``reply`` line echoing it (a box
        that echoes no tags: the first ``reply`` line, which a heartbeat crossing the ping can be)."""
        with self._cv:
            start = len(self._lines)
        sent_ns = time.monotonic_ns()
        if not self._box.send(kind, *fields):
            raise CalibrationError(f"event box {self.url}: lost while sending ${kind}",
                                   todo="check the cable; `gazetable doctor` shows the box's echo")
        deadline = time.monotonic() + self.reply_timeout_s
        with self._cv:
            while True:
                for got, rx_ns in self._lines[start:]:
                    if self._answers(got, rx_ns, reply=reply, sent_ns=sent_ns, tag=tag):
                        self.echoes_tags |= bool(tag) and len(got) > 2
                        del self._lines[:]
                        return sent_ns, got, rx_ns
                left = deadline - time.monotonic()
                if left <= 0:
                    raise CalibrationError(
                        f"event box {self.url}: no ${reply} answer to ${kind} within {self.reply_timeout_s:.1f} s",
                        todo="check the port and baud rate (eventbox.url, eventbox.baudrate); the box's firmware "
                             "must answer $PING with $HB and $FLASH with $LED")
                self._cv.wait(left)

    def _answers(self, got: list[str], rx_ns: int, *, reply: str, sent_ns: int, tag: str) -> bool:
        if got[0] != reply or rx_ns < sent_ns:
            return False
        if not tag:
            return True
        if len(got) > 2:  # tagged: ours, or a late answer to an earlier ping
            return got[-1] == tag
        return not self.echoes_tags  # untagged: a heartbeat, or the answer of a box that echoes no tags

    def ping(self) -> PingSample:
        self._pings += 1
        tag = str(self._pings)
        sent_ns, fields, rx_ns = self._request("HB", "PING", tag, tag=tag)
        return PingSample(sent_ns, rx_ns, _int(fields, 1, self.url))

    def flash(self, duration_ms: int) -> FlashReply:
        sent_ns, fields, rx_ns = self._request("LED", "FLASH", int(duration_ms))
        return FlashReply(sent_ns, rx_ns, _int(fields, 1, self.url), _int(fields, 2, self.url))


def _int(fields: list[str], i: int, url: str) -> int:
    try:
        return int(fields[i])
    except (IndexError, ValueError):
        raise CalibrationError(f"event box {url}: reply {fields} lacks field {i}",
                               todo="update the box's firmware to the protocol in docs/INTERFACES.md") from None
