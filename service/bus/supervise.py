"""The supervisor's view of the clinic's tables, live through the router.

Which tables run comes from their liveliness tokens (``gazetable/*/alive``, kept current by a
liveliness subscriber with history); what each is doing from its ``state`` queryable, asked per
table (each answer is then that table's), all at once so one slow table costs one timeout, not
one each.
"""

from __future__ import annotations

import json
import logging
import threading
import time
from typing import Any

import zenoh

logger = logging.getLogger(__name__)

ALIVE = "gazetable/*/alive"


class TablesWatch:
    """Live tables on the Zenoh ``session`` (a supervisor certificate's: subscribe and ask only)."""

    def __init__(self, session: zenoh.Session, *, query_timeout_s: float = 1.5) -> None:
        self.session = session
        self.query_timeout_s = query_timeout_s
        self._alive: dict[str, float] = {}
        self._lock = threading.Lock()
        self._sub = session.liveliness().declare_subscriber(ALIVE, self._on_token, history=True)

    def _on_token(self, sample: zenoh.Sample) -> None:
        parts = str(sample.key_expr).split("/")
        if len(parts) != 3:
            return
        with self._lock:
            if sample.kind == zenoh.SampleKind.PUT:
                self._alive[parts[1]] = time.time()
            else:
                self._alive.pop(parts[1], None)
                logger.info("table %s left the bus", parts[1])

    def alive(self) -> list[str]:
        with self._lock:
            return sorted(self._alive)

    def tables(self) -> list[dict[str, Any]]:
        """Each live table's state answer (``state`` None when it did not answer in time), with
        the time its token appeared."""
        with self._lock:
            since = dict(self._alive)
        asked = {t: self.session.get(f"gazetable/{t}/state", timeout=self.query_timeout_s) for t in sorted(since)}
        out = []
        for table, replies in asked.items():
            state = None
            for reply in replies:
                if reply.ok is not None:
                    try:
                        state = json.loads(reply.ok.payload.to_bytes())
                    except ValueError:
                        logger.warning("table %s: its state answer is not JSON", table)
                    break
            out.append({"table_id": table, "alive_since_s": since[table], "state": state})
        return out

    def close(self) -> None:
        try:
            self._sub.undeclare()
        except zenoh.ZError as exc:
            logger.debug("liveliness subscriber undeclare: %s", exc)
