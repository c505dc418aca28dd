"""The clinic side of ``gazetable run``: replication of the store, a child's calibration and
prior taken from the clinic store when their session starts, and the watch on the TLS link to
the clinic router. Nothing here is on the frame loop; each part is off without its config."""

from __future__ import annotations

import logging
from collections.abc import Callable, Sequence
from typing import Any

from gazetable.service.config import Config
from gazetable.service.store import Store

logger = logging.getLogger(__name__)


def start_replication(config: Config, store: Store) -> tuple[Any, Any]:
    """The clinic client (web pages, child codes) and the running replicator of ``config.clinic``."""
    from gazetable.service.clinic.client import Clinic
    from gazetable.service.clinic.replicate import Replicator

    assert config.clinic is not None
    clinic = Clinic(config.clinic, where=config.table_id)
    return clinic, Replicator(store, config.clinic, table_id=config.table_id).start()


def child_follower(config: Config, *, store: Store, clinic: Any,
                   stages: Sequence[Any]) -> Callable[[str | None], None] | None:
    """``follow(code)`` for session starts (None without a clinic store): the child's calibration
    and prior from the clinic into this store, the prior book told to read it again."""
    if clinic is None:
        return None
    from gazetable.service.clinic.follow import follow_child

    books = {id(s.priors): s.priors for s in stages if hasattr(s, "priors") and hasattr(s.priors, "forget")}

    def forget(code: str, _key: str) -> None:
        for book in books.values():
            book.forget(code)

    def follow(code: str | None) -> None:
        if code:
            follow_child(store, clinic, code, table_id=config.table_id, on_changed=forget)
    return follow


def watch_clinic_link(config: Config, bus: Any) -> Any:
    """The TLS link watch on the bus's ``tls/`` connect endpoints (None when there are none); the
    table's own certificate is checked first and every problem logged."""
    tls = bus.config.tls
    if tls is None or not any(ep.startswith("tls/") for ep in bus.config.connect):
        return None
    from gazetable.service.bus.tls import LinkWatch
    from gazetable.service.clinic.certs import node_cert_problems

    for problem in node_cert_problems(ca=tls.ca, cert=tls.cert, key=tls.key, common_name=config.table_id):
        logger.error("zenoh.tls: %s", problem)
    return LinkWatch(list(bus.config.connect), tls, linked=lambda: bool(bus.session.info.routers_zid())).start()
