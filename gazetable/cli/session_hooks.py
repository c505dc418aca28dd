"""What the composition root hooks to the end of a session and to a therapist's corrections.

- a session that stops (the API, the dashboard, the service stopping, a crash found at start)
  gets its summary written (web/summary.py), off the request thread;
- a correction naming a table object teaches the child's learned prior: handed to the running
  episode stage (which owns the prior and applies it between frames), or, without analysis,
  straight to a prior book on the store; a correction to a session that has ended rewrites
  its summary, so the report counts it.
"""

from __future__ import annotations

import logging
from collections.abc import Callable
from typing import Any

from gazetable.service.daemon import Daemon
from gazetable.service.store import Store

logger = logging.getLogger(__name__)


def session_summaries(store: Store) -> Any:
    """The summary writer on ``store`` (None when the web part is not installed)."""
    try:
        from gazetable.web.storeview import StoreView
        from gazetable.web.summary import SessionSummaries
    except ImportError:
        return None
    return SessionSummaries(StoreView(store))


def stop_hook(daemon: Daemon, summaries: Any) -> Callable[[int], None]:
    """The API's and dashboard's session stop: the daemon stops storing, the summary is written."""
    def on_stop(session_id: int) -> None:
        daemon.detach_session(session_id)
        if summaries is not None:
            summaries.request(session_id)
    return on_stop


def correction_hook(daemon: Daemon, store: Store, summaries: Any) -> Callable[[dict[str, Any], Any], None]:
    """Corrections reach the child's prior (a Confirmation) and a finished session's summary."""
    stage = next((s for s in daemon.pipeline.stages if callable(getattr(s, "learn_confirmed", None))), None)

    def on_correction(row: dict[str, Any], confirm: Any) -> None:
        if confirm is not None:
            if stage is not None:
                stage.learn_confirmed(confirm.child_code, confirm.mean_uv, confirm.size_mm, others=confirm.others)
            else:
                from gazetable.service.attention.prior import PriorBook

                PriorBook(store).learn(confirm.child_code, confirm.mean_uv, confirm.size_mm, others=confirm.others)
            logger.info("correction %s: child %s's prior learns %s", row.get("id"), confirm.child_code,
                        confirm.object_id)
        if summaries is not None and row.get("session_id") != daemon.session_id:
            summaries.request(int(row["session_id"]))
    return on_correction
