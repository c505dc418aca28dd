"""The rules by which a child's calibration and prior follow them between tables."""

from __future__ import annotations

import json

from gazetable.service.attention.prior import ObjectPrior
from gazetable.service.clinic.follow import ORIGIN, merged_prior, newest_calibration


def _cal(a0: float, **extra: object) -> str:
    return json.dumps({"a0": a0, "a1": 0.05, "b0": 2.9, "b1": -0.02, **extra})


def test_the_newest_passing_calibration_by_server_order_wins():
    rows = [("tA", _cal(2.0), 10), ("tB", _cal(2.5), 20), ("tC", _cal(3.0, passed=False), 30)]
    value, source = newest_calibration("C1", None, rows, table_id="tD")
    assert source == "table tB" and json.loads(value)["a0"] == 2.5
    assert json.loads(value)[ORIGIN] == {"table": "tB", "server_seq": 20}
    # the copy sent back from tD keeps tB's place in the order: a later one of tA still wins over it
    rows += [("tD", value, 40), ("tA", _cal(2.2), 35)]
    value2, source2 = newest_calibration("C1", value, rows, table_id="tD")
    assert source2 == "table tA" and json.loads(value2)["a0"] == 2.2


def test_a_change_made_here_and_not_yet_sent_is_the_newest():
    rows = [("tA", _cal(2.0), 10), ("tB", _cal(2.5), 20)]
    assert newest_calibration("C1", _cal(2.7), rows, table_id="tB") == (None, "this table")
    assert newest_calibration("C1", _cal(2.5), rows + [("tA", _cal(2.1), 30)], table_id="tB")[1] == "table tA"
    assert newest_calibration("C1", None, [], table_id="tB") == (None, "none")


def test_priors_merge_by_sample_id_and_old_priors_get_the_same_ids_everywhere():
    a, b = ObjectPrior(), ObjectPrior()
    for i in range(3):
        a.learn((0.1, 0.02 * i), 40.0 + i)
    b.learn((-0.1, 0.0), 30.0)
    merged, how = merged_prior("C1", a.to_json(), [("tB", b.to_json(), 5), ("tA", a.to_json(), 4)], table_id="tA")
    assert "1 samples of table(s) tB" in how and len(ObjectPrior.from_json(merged, where="m").samples) == 4
    assert merged_prior("C1", merged, [("tB", b.to_json(), 5)], table_id="tA") == (None, "this table (4 samples)")
    v2 = json.loads(a.to_json())
    v2["version"] = 2
    del v2["ids"]
    one = ObjectPrior.from_json(json.dumps(v2), where="x")
    assert one.ids == ObjectPrior.from_json(json.dumps(v2), where="y").ids and len(set(one.ids)) == 3
