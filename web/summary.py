"""The session summary written when a session stops: its report (HTML), the PDF and its indices.

Stored in the store (``summaries``) so the session page shows it, the child's page reads the
indices of many sessions cheaply, backups and erasure treat it like the session's other rows.
Written off the request thread (a report takes about a second of CPU); the log names it. A
service stopped by a signal leaves its session's for the next start (``catch_up``), so a stop
is not held up by a report: systemd and the operator wait for it.
"""

from __future__ import annotations

import logging
import queue
import threading
import time

from gazetable.web.storeview import StoreView, StoreViewError

logger = logging.getLogger(__name__)

_STOP = -1
CATCH_UP_SESSIONS = 10  # the most recent ended sessions without a summary written at start

def write_summary(view: StoreView, session_id: int) -> dict[str, int]:
    """Render and store one session's summary now; returns the sizes written (bytes)."""
    from gazetable.web.indices import session_indices
    from gazetable.web.pdf import render_pdf
    from gazetable.web.report import render_report

    t0 = time.process_time()
    data = view.report_data(session_id)
    html, pdf = render_report(data), render_pdf(data)
    view.store.put_summary(session_id, html=html, pdf=pdf, indices=session_indices(data).to_dict())
    sizes = {"html": len(html.encode("utf-8")), "pdf": len(pdf)}
    logger.info("session %d summary written: report %d kB, PDF %d kB (%.1f s CPU); shown at /ui/sessions/%d",
                session_id, sizes["html"] // 1024, sizes["pdf"] // 1024, time.process_time() - t0, session_id)
    return sizes


class SessionSummaries:
    """Writes summaries in one background thread, in the order asked; ``close`` finishes them."""

    def __init__(self, view: StoreView) -> None:
        self.view = view
        self._q: queue.Queue[int] = queue.Queue()
        self.written: list[int] = []
        self._thread = threading.Thread(target=self._run, name="session-summary", daemon=True)
        self._thread.start()

    def request(self, session_id: int) -> None:
        """Write (or rewrite) ``session_id``'s summary soon."""
        self._q.put(int(session_id))

    def catch_up(self, *, limit: int = CATCH_UP_SESSIONS) -> list[int]:
        """Ask for the summaries of the most recent ended sessions that have none (the service
        stopped by a signal, or a crash interrupted them); older ones render on demand."""
        have = set(self.view.store.summary_indices())
        missing = [int(s["id"]) for s in self.view.store.list_sessions()
                   if s.get("state") != "running" and int(s["id"]) not in have][-limit:]
        for sid in missing:
            self.request(sid)
        if missing:
            logger.info("writing the summaries of session(s) %s, which ended without one", missing)
        return missing

    def _run(self) -> None:
        while True:
            sid = self._q.get()
            if sid == _STOP:
                return
            try:
                write_summary(self.view, sid)
                self.written.append(sid)
            except StoreViewError as exc:
                logger.warning("session %d: no summary written: %s", sid, exc)
            except Exception:  # noqa: BLE001 - one session's failure must not stop the others'
                logger.exception("session %d: writing its summary failed", sid)

    def close(self, *, timeout_s: float = 15.0) -> None:
        """Write what was asked, then stop the thread."""
        self._q.put(_STOP)
        self._thread.join(timeout_s)
        if self._thread.is_alive():
            logger.error("session summaries still being written after %.0f s; left unfinished", timeout_s)
