"""A child follows: at a session's start this table takes the child's calibration and prior from
the clinic store into its own store (its fallback copy), before the session's first frame.

Each followed child parameter has its rule (:data:`FOLLOWED`): the gaze calibration is the
newest passing one in the clinic's server order (every table's stays in the clinic store); the
learned object prior is the union, by sample id, of every table's confirmed fixations, refitted.
A value copied from another table keeps its origin (``clinic_origin``: table and server order),
so the copy sent back does not count as a newer calibration. With the clinic store down the
table's own copy is used, and the log says so.
"""

from __future__ import annotations

import json
import logging
import math
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any, Protocol

from gazetable.service.attention.prior import PRIOR_KEY, ObjectPrior
from gazetable.service.clinic.client import Clinic
from gazetable.service.clinic.pg import ClinicStoreError

logger = logging.getLogger(__name__)

GAZE_MODEL_KEY = "gaze_model"
ORIGIN = "clinic_origin"


class ParamStore(Protocol):
    def get_child_param(self, code: str, key: str) -> str | None: ...

    def set_child_param(self, code: str, key: str, value_json: str) -> None: ...


@dataclass(slots=True)
class Followed:
    """What a session start took from where (``source``: clinic or local), in one log line."""

    code: str
    source: str
    message: str
    taken: dict[str, str] = field(default_factory=dict)  # key -> where the value in force came from


Rows = list[tuple[str, str, int]]  # (table_id, value_json, server_seq) of one key at every table


def _passing(value: dict[str, Any]) -> bool:
    """A calibration counts unless it says it failed (``passed: false`` or a fail status)."""
    return value.get("passed", True) is not False and str(value.get("status", "pass")).lower() not in ("fail", "failed")


def _order(value: dict[str, Any], seq: int) -> int:
    origin = value.get(ORIGIN)
    return int(origin["server_seq"]) if isinstance(origin, dict) and "server_seq" in origin else seq


def _plain(value: dict[str, Any]) -> dict[str, Any]:
    return {k: v for k, v in value.items() if k != ORIGIN}


def newest_calibration(code: str, local: str | None, rows: Rows, *, table_id: str) -> tuple[str | None, str]:
    """The newest passing calibration by the clinic's order (a change made here and not yet sent
    is the newest of all); returns the value to store here (None: keep the local one) and where
    the one in force comes from."""
    candidates: list[tuple[float, str, dict[str, Any]]] = []
    for t, v, seq in rows:
        value = json.loads(v)
        if t != table_id and _passing(value):
            candidates.append((_order(value, seq), (value.get(ORIGIN) or {}).get("table", t), value))
    mine = json.loads(local) if local else None
    if mine is not None and _passing(mine):
        sent = [(json.loads(v), seq) for t, v, seq in rows if t == table_id]
        if ORIGIN in mine:
            order: float = _order(mine, 0)
        elif sent and _plain(sent[-1][0]) == _plain(mine):
            order = sent[-1][1]
        else:
            order = math.inf
        candidates.append((order, (mine.get(ORIGIN) or {}).get("table", "this table"), mine))
    if not candidates:
        return None, "none"
    order, source, value = max(candidates, key=lambda c: c[0])
    where = source if source == "this table" else f"table {source}"
    if mine is not None and _plain(mine) == _plain(value):
        return None, where
    return json.dumps({**_plain(value), ORIGIN: {"table": source, "server_seq": int(order)}}), where


def merged_prior(code: str, local: str | None, rows: Rows, *, table_id: str) -> tuple[str | None, str]:
    """This table's prior with every other table's confirmed fixations added (a union by sample id)."""
    where = f"child {code} {PRIOR_KEY}"
    try:
        prior = ObjectPrior.from_json(local, where=where) if local else ObjectPrior()
    except ValueError:
        prior = ObjectPrior()  # the prior book reports and resets a corrupt local copy
    added, tables = 0, set()
    for t, v, _ in rows:
        try:
            n = prior.merge(ObjectPrior.from_json(v, where=f"{where} from table {t}"))
        except ValueError as exc:
            logger.warning("clinic store: %s; skipped", exc)
            continue
        if n:
            added += n
            tables.add(t)
    if not added:
        return None, f"this table ({len(prior.samples)} samples)"
    return prior.to_json(), f"{added} samples of table(s) {', '.join(sorted(tables))} merged ({len(prior.samples)} in all)"


FOLLOWED: dict[str, Callable[..., tuple[str | None, str]]] = {
    GAZE_MODEL_KEY: newest_calibration,
    PRIOR_KEY: merged_prior,
}


def follow_child(store: ParamStore, clinic: Clinic, code: str, *, table_id: str,
                 on_changed: Callable[[str, str], None] | None = None) -> Followed:
    """Bring ``code``'s followed parameters from the clinic store into ``store``.

    ``on_changed(code, key)`` is called for each value replaced here (the prior book forgets its
    cached prior). Never raises for the clinic's sake: unreachable means this table's own copy.
    """
    try:
        rows = clinic.child_params(code, list(FOLLOWED))
    except ClinicStoreError as exc:
        msg = f"child {code}: clinic store unreachable ({exc}); using this table's own calibration and prior"
        logger.warning("%s", msg)
        return Followed(code=code, source="local", message=msg)
    taken = {}
    for key, rule in FOLLOWED.items():
        value, source = rule(code, store.get_child_param(code, key), [(t, v, s) for t, k, v, s in rows if k == key],
                             table_id=table_id)
        taken[key] = source
        if value is not None:
            store.set_child_param(code, key, value)
            if on_changed is not None:
                on_changed(code, key)
    msg = f"child {code}: from the clinic store: " + "; ".join(f"{k} {v}" for k, v in taken.items())
    logger.info("%s", msg)
    return Followed(code=code, source="clinic", message=msg, taken=taken)
