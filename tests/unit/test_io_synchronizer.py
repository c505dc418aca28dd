"""Synchronizer: matching, tolerance, missing sensors, skew, bad frames, skipping (service/synchronizer.py)."""

from __future__ import annotations

import threading
import time

import numpy as np
import pytest

from gazetable.core.types import Frame
from gazetable.service.synchronizer import Synchronizer

P = 33_333_333
IMG = np.zeros((8, 10, 3), np.uint8)


def _f(sid: str, seq: int, t_ns: int, img: np.ndarray = IMG) -> Frame:
    return Frame(sid, seq, t_ns, img)


def _feed(sync: Synchronizer, n: int, offsets_ns: dict[str, int], *, t0: int = 10**12) -> None:
    for k in range(n):
        for sid, off in offsets_ns.items():
            sync.push(_f(sid, k, t0 + k * P + off))


def test_complete_framesets_with_skew_stats():
    sync = Synchronizer(["a", "b", "c"], period_ns=P, buffer_len=32)
    _feed(sync, 20, {"a": 0, "b": 3_000_000, "c": -5_000_000})
    sets = [sync.next(0.1) for _ in range(19)]
    assert all(fs is not None and not fs.missing and set(fs.frames) == {"a", "b", "c"} for fs in sets)
    assert [fs.seq for fs in sets] == list(range(19))
    assert np.all(np.diff([fs.t_ref_ns for fs in sets]) == P)
    assert [fs.frames["b"].seq for fs in sets] == list(range(19))
    st = sync.stats()
    assert st["sensors"]["b"]["skew_p95_ms"] == 3.0 and st["sensors"]["c"]["skew_p50_ms"] == 5.0
    assert st["sensors"]["a"]["skew_p95_ms"] == 0.0 and st["complete"] == 19 and st["dropped_framesets"] == 0


def test_out_of_tolerance_sensor_is_missing_and_deadline_decides():
    sync = Synchronizer(["a", "b"], period_ns=P, tolerance_ns=5_000_000, buffer_len=16)
    _feed(sync, 10, {"a": 0, "b": 12_000_000})  # b always 12 ms late: outside 5 ms
    fs = sync.next(0.1)
    assert fs is not None and fs.missing == ("b",) and set(fs.frames) == {"a"}
    assert sync.stats()["sensors"]["b"]["missing"] == 1


def test_dead_sensor_listed_missing_without_blocking_long():
    sync = Synchronizer(["a", "dead"], period_ns=P)
    t0 = time.monotonic_ns()
    for k in range(3):
        sync.push(_f("a", k, t0 + k * P))
    start = time.monotonic()
    fs = sync.next(1.0)
    waited = time.monotonic() - start
    assert fs is not None and fs.missing == ("dead",)
    assert waited < 0.5  # the deadline (t_ref + tolerance + one period), not the timeout


def test_bad_frames_ignored_and_counted_per_sensor():
    sync = Synchronizer(["a", "b"], period_ns=P)
    t0 = 10**12
    sync.push(_f("a", 0, t0))
    sync.push(_f("b", 0, t0))
    assert sync.push(_f("a", 1, t0 - P)) == 0  # backwards
    sync.push(_f("b", 1, t0 + P, IMG.astype(np.float32)))  # wrong dtype
    sync.push(_f("b", 2, t0 + P, IMG[:4]))  # wrong shape (learnt from first frame)
    sync.push(_f("zzz", 0, t0))  # unknown sensor
    sync.push(_f("a", 1, t0 + P))
    sync.push(_f("b", 1, t0 + P + 1000))
    st = sync.stats()
    assert st["sensors"]["a"]["bad_frames"] == 1 and st["sensors"]["b"]["bad_frames"] == 2
    assert st["bad_frames"] == 3 and st["unknown_sensor_frames"] == 1
    sets = [sync.next(0.1), sync.next(0.1)]
    assert all(not fs.missing for fs in sets)
    assert sets[1].frames["b"].image.dtype == np.uint8


def test_ticks_follow_reference_clock_drift():
    sync = Synchronizer(["a", "b"], period_ns=P)
    drift = 1.001  # reference runs 0.1 % slow: un-snapped ticks would walk off it
    for k in range(400):
        t = 10**12 + int(k * P * drift)
        sync.push(_f("a", k, t))
        sync.push(_f("b", k, t + 2_000_000))
        if k >= 1:
            fs = sync.next(0.1)
            assert fs is not None and not fs.missing, k
    assert sync.stats()["sensors"]["a"]["skew_p95_ms"] == 0.0


def test_stale_ticks_skipped_and_counted_after_outage():
    sync = Synchronizer(["a"], period_ns=P, buffer_len=4)
    t0 = 10**12
    sync.push(_f("a", 0, t0))
    assert sync.next(0.1).t_ref_ns == t0
    for k in range(10, 20):  # ten periods of nothing, then a burst overflowing the buffer
        sync.push(_f("a", k, t0 + k * P))
    fs = sync.next(0.1)
    st = sync.stats()
    assert fs.frames["a"].seq == 16 and st["sensors"]["a"]["overflow_drops"] == 6
    assert st["dropped_framesets"] == 15


def test_push_never_blocks_while_consumer_waits():
    sync = Synchronizer(["a", "b"], period_ns=P)
    got = []
    consumer = threading.Thread(target=lambda: got.append(sync.next(2.0)))
    consumer.start()
    time.sleep(0.05)
    t = time.monotonic_ns()
    start = time.perf_counter()
    for k in range(200):
        sync.push(_f("a", k, t + k * P))
    assert time.perf_counter() - start < 0.5
    consumer.join(3)
    assert got and got[0] is not None


def test_decides_without_waiting_for_next_frame_when_no_closer_one_can_come():
    sync = Synchronizer(["a", "b"], period_ns=P)
    t = time.monotonic_ns() + 10**10  # far before any deadline: only "settled" can decide
    sync.push(_f("a", 0, t))
    sync.push(_f("b", 0, t - 2_000_000))  # 2 ms early: b's next frame (~33 ms later) is farther
    fs = sync.next(0.05)
    assert fs is not None and not fs.missing and fs.frames["b"].seq == 0
    sync.push(_f("a", 1, t + P))
    sync.push(_f("b", 1, t + P - 20_000_000))  # 20 ms early: outside tolerance, its next may be closer
    assert sync.next(0.05) is None
    sync.push(_f("b", 2, t + P + 1_000_000))
    fs = sync.next(0.05)
    assert fs is not None and fs.frames["b"].seq == 2


def test_reference_mode_decides_on_the_reference_frame_without_waiting_for_others():
    sync = Synchronizer(["a", "b"], period_ns=P, wait_for="reference")
    t = time.monotonic_ns() + 10**10  # far before any deadline: only the reference frame can decide
    sync.push(_f("b", 0, t - 20_000_000))  # 20 ms older: outside "all"'s tolerance, inside the lookback
    assert sync.next(0.05) is None  # the reference frame is not there yet: nothing decides
    sync.push(_f("b", 1, t - 10_000_000))
    sync.push(_f("a", 0, t))
    fs = sync.next(0.05)
    assert fs is not None and fs.t_ref_ns == t and not fs.missing and fs.frames["b"].seq == 1
    # b's next frame is late: its last one serves this tick too (2 periods back at most), counted
    sync.push(_f("a", 1, t + P))
    fs = sync.next(0.05)
    assert fs is not None and not fs.missing and fs.frames["b"].seq == 1
    assert sync.stats()["reused_frames"] == 1
    # two periods later b's old frame is beyond the lookback: b is missing, a's tick still decides
    sync.push(_f("a", 2, t + 2 * P))
    fs = sync.next(0.05)
    assert fs is not None and fs.missing == ("b",) and fs.frames["a"].seq == 2
    # the same first input in the default mode waits for b (20 ms early could still get closer)
    allm = Synchronizer(["a", "b"], period_ns=P)
    allm.push(_f("b", 0, t - 20_000_000))
    allm.push(_f("a", 0, t))
    assert allm.next(0.05) is None


def test_reference_mode_follows_set_reference_onto_the_new_sensors_phase():
    sync = Synchronizer(["a", "b", "c"], period_ns=P, wait_for="reference", buffer_len=16)
    t0 = time.monotonic_ns() + 10**10
    off = {"a": 0, "b": 12_000_000, "c": -9_000_000}
    for k in range(3):
        for sid in ("c", "a", "b"):
            sync.push(_f(sid, k, t0 + k * P + off[sid]))
    first = [sync.next(0.05) for _ in range(3)]
    assert [fs.t_ref_ns - t0 for fs in first] == [0, P, 2 * P]  # on a's frames
    assert all(not fs.missing for fs in first)
    sync.set_reference("b")
    with pytest.raises(ValueError, match="not in"):
        sync.set_reference("nope")
    for k in range(3, 6):
        for sid in ("c", "a"):  # b's frame of this period not yet in: no decision
            sync.push(_f(sid, k, t0 + k * P + off[sid]))
        assert sync.next(0.02) is None
        sync.push(_f("b", k, t0 + k * P + off["b"]))
        fs = sync.next(0.05)
        assert fs is not None and fs.t_ref_ns == t0 + k * P + off["b"] and not fs.missing
        assert fs.frames["a"].seq == k and fs.frames["c"].seq == k  # each the newest before b's
    st = sync.stats()
    assert st["reference_sensor"] == "b" and st["reference_changes"] == 1 and st["wait_for"] == "reference"


def test_reference_mode_rejects_bad_options():
    with pytest.raises(ValueError, match="wait_for"):
        Synchronizer(["a"], period_ns=P, wait_for="some")  # type: ignore[arg-type]
    with pytest.raises(ValueError, match="lookback_ns"):
        Synchronizer(["a"], period_ns=P, wait_for="reference", lookback_ns=-1)


def test_reference_mode_reuses_a_side_frame_up_to_two_periods_old():
    """A side camera whose frame lands 0.6 periods after the reference's, delivered late once:
    its previous frame (1.6 periods old) still serves; 2.6 periods old does not."""
    sync = Synchronizer(["a", "b"], period_ns=P, wait_for="reference")
    t = time.monotonic_ns() + 10**10
    sync.push(_f("b", 0, t - int(1.6 * P)))
    sync.push(_f("a", 0, t))
    fs = sync.next(0.05)
    assert fs is not None and not fs.missing and fs.frames["b"].seq == 0
    sync.push(_f("a", 1, t + P))  # 2.6 periods after b's frame
    fs = sync.next(0.05)
    assert fs is not None and fs.missing == ("b",)


def test_a_paced_source_is_decided_by_its_data_not_the_host_clock():
    """Stamps far behind the host clock (a replay paced by the pipeline) and a pause in its data:
    with ``host_clock`` False no tick is given up to the host clock (none decided missing)."""
    live = Synchronizer(["a", "b"], period_ns=P, wait_for="reference")
    paced = Synchronizer(["a", "b"], period_ns=P, wait_for="reference")
    paced.host_clock = False
    t = time.monotonic_ns() - 10**10  # ten seconds behind the host clock
    for sync in (live, paced):
        sync.push(_f("b", 0, t - 5_000_000))
        sync.push(_f("a", 0, t))
        assert (fs := sync.next(0.05)) is not None and not fs.missing
        sync.push(_f("b", 1, t + P - 5_000_000))  # the reference frame of the next tick is not in yet
    assert live.next(0.05) is not None  # the host clock gave the tick up: a FrameSet without it
    assert paced.next(0.3) is None  # waits for the data
    paced.push(_f("a", 1, t + P))
    fs = paced.next(0.05)
    assert fs is not None and not fs.missing and fs.t_ref_ns == t + P
def test_latency_offsets_pair_frames_by_exposure_time():
    # b's frames reach the host 70 ms (two periods and a bit) after a's of the same exposure
    lag = {"a": 0, "b": 70_000_000}
    plain = Synchronizer(["a", "b"], period_ns=P, buffer_len=32)
    fixed = Synchronizer(["a", "b"], period_ns=P, buffer_len=32, offsets_ns={"b": 70_000_000})
    for sync in (plain, fixed):
        _feed(sync, 20, lag)
    before = [plain.next(0.1) for _ in range(12)]
    after = [fixed.next(0.1) for _ in range(12)]
    # paired by arrival, a's exposure k meets b's exposure k - 2; corrected, the same exposure
    assert {fs.frames["a"].seq - fs.frames["b"].seq for fs in before if "b" in fs.frames} == {2}
    assert all(fs is not None and fs.frames["a"].seq == fs.frames["b"].seq for fs in after)
    assert after[0].frames["b"].t_ns == after[0].frames["a"].t_ns  # the stamp itself is corrected
    assert fixed.stats()["offsets_ms"] == {"b": 70.0} and fixed.stats()["sensors"]["b"]["skew_p95_ms"] == 0.0


def test_latency_offsets_refuse_unknown_sensors_and_absurd_values():
    sync = Synchronizer(["a", "b"], period_ns=P)
    with pytest.raises(ValueError, match=r"sensor\(s\) \['c'\]"):
        sync.set_offsets({"c": 1})
    with pytest.raises(ValueError, match="1 s or more"):
        sync.set_offsets({"a": 2_000_000_000})


def test_reference_mode_waits_for_a_slower_sensors_frame_of_the_same_exposure():
    """Frames pushed as they arrive (stamp order): b lags a by 50 ms. Decided on a's frame alone,
    corrected b would be an older exposure; waiting until b's frame of that exposure is due pairs them."""
    def run(offsets: dict[str, int]) -> list:
        sync = Synchronizer(["a", "b"], period_ns=P, buffer_len=32, wait_for="reference", reference_sensor="a",
                            offsets_ns=offsets, host_slack_ns=10**15)
        arrivals = sorted((t0, sid, k) for k in range(30) for sid, t0 in
                          (("a", 10**12 + k * P), ("b", 10**12 + k * P + 50_000_000)))
        out = []
        for t, sid, k in arrivals:
            sync.push(_f(sid, k, t))
            while (fs := sync.next(0.0)) is not None:
                out.append(fs)
        return out
    raw, fixed = run({}), run({"b": 50_000_000})
    # by arrival, a's frame k meets the b frame that had arrived, two exposures older
    assert {fs.frames["a"].seq - fs.frames["b"].seq for fs in raw[3:] if "b" in fs.frames} == {2}
    assert all(fs.frames["a"].seq == fs.frames["b"].seq for fs in fixed[3:]), [
        (fs.frames["a"].seq, fs.frames.get("b") and fs.frames["b"].seq) for fs in fixed]
