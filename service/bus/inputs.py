"""Decoding of what clients send us (``cue``, ``marker``): bad messages are counted, not fatal.

A robot or tablet in the room may send anything; one malformed message must never stop the
daemon or flood the journal, so each kind of fault is logged once and then only counted.
"""

from __future__ import annotations

import json
import logging
import threading
from collections import Counter
from typing import Callable, Generic, TypeVar

from gazetable.core.wire import WireError, WireMessage

logger = logging.getLogger(__name__)

M = TypeVar("M", bound=WireMessage)
MAX_INPUT_BYTES = 64 * 1024


class InputDecoder(Generic[M]):
    """Turns payload bytes into ``msg_type`` and hands it to ``deliver``.

    Faults are grouped as ``too_large``, ``not_utf8``, ``not_json``, ``bad_message`` and
    ``callback_error`` (the receiver raised); :meth:`stats` returns the counts.
    """

    def __init__(self, name: str, msg_type: type[M], deliver: Callable[[M], object]) -> None:
        self.name = name
        self._type = msg_type
        self._deliver = deliver
        self._lock = threading.Lock()
        self._counts: Counter[str] = Counter()
        self._logged: set[str] = set()

    def _fault(self, kind: str, detail: str) -> None:
        with self._lock:
            self._counts[kind] += 1
            first = kind not in self._logged
            self._logged.add(kind)
        if first:
            logger.warning("ignored malformed %s message (%s): %s; further ones are only "
                           "counted", self.name, kind, detail)

    def feed(self, payload: bytes) -> M | None:
        """Decode one payload; returns the message delivered, or None if it was ignored."""
        if len(payload) > MAX_INPUT_BYTES:
            self._fault("too_large", f"{len(payload)} bytes > {MAX_INPUT_BYTES}")
            return None
        try:
            text = payload.decode("utf-8")
        except UnicodeDecodeError as exc:
            self._fault("not_utf8", str(exc))
            return None
        try:
            data = json.loads(text)
        except (json.JSONDecodeError, RecursionError) as exc:
            self._fault("not_json", str(exc)[:200])
            return None
        try:
            msg = self._type.from_dict(data)
        except (WireError, TypeError, ValueError, RecursionError) as exc:
            self._fault("bad_message", str(exc)[:200])
            return None
        try:
            self._deliver(msg)
        except Exception as exc:  # the receiver's bug must not kill Zenoh's thread
            self._fault("callback_error", repr(exc)[:200])
            return None
        with self._lock:
            self._counts["ok"] += 1
        return msg

    def stats(self) -> dict[str, int]:
        """Counts by outcome: ``ok`` and each fault kind; ``malformed`` is the faults' sum."""
        with self._lock:
            out = dict(self._counts)
        out["malformed"] = sum(v for k, v in out.items() if k != "ok")
        out.setdefault("ok", 0)
        return out
