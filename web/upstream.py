"""What the API's proxy needs to reach the viser dashboard: its loopback port and per-start secret.

viser's own server answers only requests that carry :data:`UPSTREAM_HEADER` with the secret
of this start (see :mod:`gazetable.web.dashboard.guard`); the proxy adds it to every request
it forwards. This module imports nothing heavy, so the API side can name it without viser.
"""

from __future__ import annotations

from dataclasses import dataclass, field

from gazetable.web.refusals import RefusalLog

UPSTREAM_HEADER = "x-gazetable-upstream"


@dataclass(frozen=True, slots=True)
class Upstream:
    """The viser server on ``host:port``, reachable with ``secret`` (never shown or logged);
    ``refused`` counts what its port turned away."""

    port: int
    secret: str = field(repr=False)
    host: str = "127.0.0.1"
    refused: RefusalLog | None = field(default=None, compare=False)

    def headers(self) -> dict[str, str]:
        return {UPSTREAM_HEADER: self.secret}
