"""InputDecoder: valid inputs delivered, every fault kind counted and logged once."""

from __future__ import annotations

import json
import logging
import random

from gazetable.core.types import Cue, Marker
from gazetable.service.bus.inputs import MAX_INPUT_BYTES, InputDecoder


def test_fault_kinds_counted_and_logged_once(caplog) -> None:  # type: ignore[no-untyped-def]
    got: list[Marker] = []
    dec = InputDecoder("marker", Marker, got.append)
    ok = Marker(1, "reward", "bus").to_dict()
    with caplog.at_level(logging.WARNING):
        for _ in range(3):
            assert dec.feed(b"\xff\xfe") is None
            assert dec.feed(b"{not json") is None
            assert dec.feed(json.dumps(dict(ok, kind="party")).encode()) is None
            assert dec.feed(b" " * (MAX_INPUT_BYTES + 1)) is None
        assert dec.feed(json.dumps(ok).encode()) == Marker(1, "reward", "bus")
    st = dec.stats()
    assert st == {"not_utf8": 3, "not_json": 3, "bad_message": 3, "too_large": 3, "ok": 1,
                  "malformed": 12}
    assert len([r for r in caplog.records if "malformed marker" in r.getMessage()]) == 4
    assert got == [Marker(1, "reward", "bus")]


def test_callback_error_is_counted_not_raised() -> None:
    def boom(_c: Cue) -> None:
        raise RuntimeError("inbox full")

    dec = InputDecoder("cue", Cue, boom)
    assert dec.feed(json.dumps(Cue(1, "robot", "cup").to_dict()).encode()) is None
    assert dec.stats()["callback_error"] == 1


def test_random_bytes_never_raise() -> None:
    rng = random.Random(1)
    dec = InputDecoder("cue", Cue, lambda _c: None)
    for _ in range(10_000):
        dec.feed(bytes(rng.randrange(256) for _ in range(rng.randrange(0, 20))))
    st = dec.stats()
    assert st["ok"] == 0 and st["malformed"] == 10_000
