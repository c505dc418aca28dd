"""Event box protocol: lines, checksums, the box clock, and 10k random bad lines."""

from __future__ import annotations

import random

import pytest

from gazetable.drivers.eventbox import (EventBoxError, EventBoxParser, checksum, encode_line,
                                        parse_line)


def test_encode_parse_round_trip_and_known_checksum() -> None:
    assert encode_line("BTN", 1, 1234) == b"$BTN,1,1234*6D\n"
    assert checksum(b"BTN,1,1234") == 0x6D
    assert parse_line(b"$LED,5,100*" + f"{checksum(b'LED,5,100'):02X}".encode() + b"\r\n") == \
        ["LED", "5", "100"]
    with pytest.raises(EventBoxError) as err:
        parse_line(b"$BTN,1,1234*6E\n")
    assert err.value.kind == "bad_checksum"
    with pytest.raises(EventBoxError) as err:
        parse_line(b"BTN,1,1234")
    assert err.value.kind == "bad_format"


def test_markers_use_min_delay_clock() -> None:
    p = EventBoxParser()
    # Heartbeat 1000 ms arrives at 10.001 s, the press 1500 ms at 10.503 s (2 ms more
    # transport delay): the press is placed at 10.501 s, from the smallest delay seen.
    assert p.feed(encode_line("HB", 1000), rx_ns=10_001_000_000) is None
    m = p.feed(encode_line("BTN", 3, 1500), rx_ns=10_503_000_000)
    assert m is not None and m.kind == "reward" and m.source == "event_box"
    assert m.t_ns == 10_501_000_000
    f = p.feed(encode_line("LED", 2000, 80), rx_ns=11_002_000_000)
    assert f is not None and f.kind == "sync_flash" and f.note == "dur_ms=80"
    assert f.t_ns == 11_001_000_000
    # A restarted box (counter back to 0) resets the mapping instead of going backwards.
    m2 = p.feed(encode_line("BTN", 1, 5), rx_ns=20_000_000_000)
    assert m2 is not None and m2.t_ns == 20_000_000_000
    assert p.counts["button"] == 2 and p.counts["heartbeat"] == 1


def test_ten_thousand_random_lines_counted() -> None:
    rng = random.Random(6)
    p = EventBoxParser()
    good = [encode_line("BTN", 2, 10)]
    kinds = ["BTN", "LED", "HB", "ZAP", ""]
    for _ in range(10_000):
        r = rng.random()
        if r < 0.3:
            line = bytes(rng.randrange(256) for _ in range(rng.randrange(0, 60)))
        elif r < 0.6:  # valid checksum, bad fields
            body = ",".join([rng.choice(kinds)] + [rng.choice(["", "-3", "x", "9" * 30, "7"])
                                                   for _ in range(rng.randrange(0, 3))])
            line = encode_line(*body.split(","))
            if line in good or body.startswith(("HB,7", "HB,9")) or body in ("LED,7,7",):
                line = line.replace(b"*", b"*0")  # keep it invalid
        elif r < 0.9:
            line = bytearray(good[0])
            line[rng.randrange(len(line) - 1)] ^= 1 << rng.randrange(8)
            line = bytes(line)
        else:
            line = b"$" + b"A" * 200 + b"*00"
        p.feed(line, rx_ns=1)  # must not raise, whatever the line
    bad = sum(v for k, v in p.counts.items() if k not in ("heartbeat", "button", "flash"))
    assert bad + p.counts["button"] + p.counts["flash"] + p.counts["heartbeat"] == 10_000
    assert bad > 9_000
