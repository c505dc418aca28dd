"""``BusStage``: publishes what one FrameSet produced, after attention and episodes ran.

It only queues the messages (service/bus/sender.py; its worker thread sends them), so a
congested link never holds up the analysis thread; the ``state`` queryable's snapshot is
updated in place.
"""

from __future__ import annotations

import logging

from collections.abc import Sequence

from gazetable.core.types import FrameSet, SensorHealth
from gazetable.service.bus.node import TableBus
from gazetable.service.bus.sender import BusSender
from gazetable.service.stage import FrameContext, Worker

logger = logging.getLogger(__name__)


class BusStage:
    """Sink stage: gaze and attention every frame; episodes as they close; objects and health
    when they change or at least every ``refresh_s`` (so a late client catches up)."""

    name = "bus"

    def __init__(self, bus: TableBus, *, refresh_s: float = 1.0, sender: BusSender | None = None) -> None:
        self.bus = bus
        self.sender = sender or BusSender(bus)
        self._refresh_ns = int(refresh_s * 1e9)
        self._last_objects: tuple | None = None
        self._objects_ns = 0
        self._last_health: dict[str, tuple] = {}
        self._health_ns: dict[str, int] = {}

    def workers(self) -> Sequence[Worker]:
        return [self.sender]

    def process(self, frameset: FrameSet, ctx: FrameContext) -> None:
        bus, send = self.bus, self.sender
        now = frameset.t_ref_ns
        if ctx.gaze is not None:
            send.gaze(ctx.gaze)
        if ctx.attention is not None:
            send.attention(ctx.attention)
        for ep in ctx.episodes:
            send.episode(ep)
        # Compare objects without their last-seen stamp: it changes every frame.
        sig = tuple((o.object_id, o.label, o.centroid_mm, o.stale) for o in ctx.objects)
        if sig != self._last_objects or now - self._objects_ns >= self._refresh_ns:
            send.objects(ctx.objects, t_ns=now)
            self._last_objects, self._objects_ns = sig, now
        for sensor_id, h in ctx.health.items():
            self._maybe_health(sensor_id, h, now)
        bus.update_state(t_ns=now, objects=ctx.objects, tracking_sensor=ctx.selected_sensor,
                         selection_reason=ctx.selection_reason, health=ctx.health,
                         attention=ctx.attention, stage_faults=ctx.stage_faults)
        if ctx.session_id is not None or ctx.child_code is not None:
            bus.set_session(session_id=ctx.session_id, child_code=ctx.child_code, running=True)

    def _maybe_health(self, sensor_id: str, h: SensorHealth, now: int) -> None:
        sig = (h.state, h.reconnects, h.message)
        if (sig != self._last_health.get(sensor_id)
                or now - self._health_ns.get(sensor_id, 0) >= self._refresh_ns):
            self.sender.health(h)
            self._last_health[sensor_id] = sig
            self._health_ns[sensor_id] = now

    def close(self) -> None:
        """Ends the sender once it sent what waits; the bus itself belongs to the composition root."""
        self.sender.close()
