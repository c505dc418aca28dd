"""``TwinDevice``: the synthetic table as a :class:`~gazetable.drivers.base.Device`.

All sensors come from one scene clock: each ``read`` renders one instant for every sensor and
returns their frames (truth filled). ``realtime=True`` paces reads to the scenario's fps on the
host clock (a slow renderer then skips scene time rather than falling behind, unless
``skip_late=False``: then every instant is rendered in order, stamped with its capture time and
delivered late, like a camera whose frames queue up); ``realtime=False`` renders every frame as
fast as possible. With a flash board attached (:meth:`TwinDevice.follow_flashes`), the event
box's LED lights as the emulated box (``drivers/twin/eventbox.py``) commands, at the host times
it wrote there. The GL context belongs to the thread that reads, so
it is (re)created on first read in a new thread.
"""

from __future__ import annotations

import logging
import threading
import time
from pathlib import Path

from gazetable.core.rig import Rig
from gazetable.core.types import Cue, Frame
from gazetable.drivers.base import Device, DeviceError, StreamInfo
from gazetable.drivers.session_format import EndOfStream
from gazetable.drivers.twin.eventbox import FlashBoard
from gazetable.drivers.twin.scenario import Scenario, ScenarioError, load_scenario
from gazetable.drivers.twin.world import TwinWorld

logger = logging.getLogger(__name__)


class TwinDevice(Device):
    """Five rendered sensors of a scripted scenario, with exact ground truth."""

    def __init__(self, scenario: Scenario | str | Path, *, rig: Rig, seed: int = 0, realtime: bool = True,
                 fps: float | None = None, loop: bool = True, sensor_ids: list[str] | None = None,
                 with_ids: bool = True, device_id: str = "twin", skip_late: bool = True) -> None:
        self.device_id = device_id
        self.rig = rig
        try:
            self.scenario = scenario if isinstance(scenario, Scenario) else load_scenario(scenario, rig=rig)
        except ScenarioError as exc:
            raise DeviceError(f"{device_id}: {exc}") from exc
        self.seed = seed
        self.realtime = realtime
        self.skip_late = skip_late
        self.fps = float(fps or self.scenario.fps)
        self.loop = loop
        self.sensor_ids = list(sensor_ids or rig.sensors)
        self.with_ids = with_ids
        self._world: TwinWorld | None = None
        self._thread: int | None = None
        self._seq = 0
        self._t0_ns = 0
        self._lock = threading.Lock()
        self._pending_cues: list[Cue] = []
        self._flash_board: FlashBoard | None = None
        self._flashes_seen = 0

    def _make_world(self) -> None:
        if self._world is not None:
            self._world.close()
        try:
            self._world = TwinWorld(self.scenario, rig=self.rig, seed=self.seed, sensor_ids=self.sensor_ids,
                                    with_ids=self.with_ids)
        except (RuntimeError, KeyError) as exc:
            raise DeviceError(f"{self.device_id}: cannot start the renderer: {exc}") from exc
        self._thread = threading.get_ident()

    def open(self) -> None:
        self._make_world()
        self._seq = 0
        self._t0_ns = time.monotonic_ns()
        logger.info("%s: scenario %s (seed %d) at %.1f fps, %s", self.device_id, self.scenario.name, self.seed,
                    self.fps, "realtime" if self.realtime else "as fast as possible")

    def streams(self) -> list[StreamInfo]:
        out = []
        for sid in self.sensor_ids:
            s = self.rig.sensor(sid)
            out.append(StreamInfo(sid, s.role, s.camera.width, s.camera.height, self.fps, s.has_depth))
        return out

    def scene_time_s(self, t_ns: int | None = None) -> float:
        """Scene time of a host-monotonic instant (default: now)."""
        return ((t_ns if t_ns is not None else time.monotonic_ns()) - self._t0_ns) / 1e9

    def handle_cue(self, cue: Cue) -> None:
        """A robot/therapist cue: the child reacts (or ignores it) as the scenario says."""
        with self._lock:
            self._pending_cues.append(cue)

    def follow_flashes(self, board: FlashBoard) -> None:
        """Light the LED for every flash the emulated box writes on ``board`` (read before each render;
        the box writes a flash before it begins, so no instant rendered after its onset misses it)."""
        self._flash_board, self._flashes_seen = board, board.count()

    def read(self, timeout_s: float = 1.0) -> list[Frame]:
        if self._world is None:
            raise DeviceError(f"{self.device_id}: read before open")
        if self._thread != threading.get_ident():
            self._make_world()
        with self._lock:
            cues, self._pending_cues = self._pending_cues, []
        for cue in cues:
            t_cue = self.scene_time_s(cue.t_ns) if self.realtime else self._seq / self.fps
            if self.loop:  # the timeline is evaluated within one lap of the scenario
                t_cue %= self.scenario.duration_s
            self._world.timeline.add_cue(t_cue, who=cue.who, target=cue.target_id, cue_id=cue.cue_id)
        period_ns = int(1e9 / self.fps)
        if self.realtime:
            now = time.monotonic_ns()
            due = self._t0_ns + self._seq * period_ns
            if due - now > timeout_s * 1e9:
                time.sleep(timeout_s)
                return []
            if due > now:
                time.sleep((due - now) / 1e9)
            elif self.skip_late:  # behind: skip to the current instant instead of queueing up lag
                self._seq = max(self._seq, int((now - self._t0_ns) // period_ns))
        flashes = self._flash_board.since(self._flashes_seen) if self._flash_board is not None else []
        self._flashes_seen += len(flashes)
        for on_ns, dur_ns in flashes:
            t_on = self.scene_time_s(on_ns)
            if self.loop:
                t_on %= self.scenario.duration_s
            self._world.timeline.add_flash(t_on, dur_ns / 1e9)
        t_s = self._seq / self.fps
        if t_s >= self.scenario.duration_s:
            if not self.loop:
                raise EndOfStream(f"{self.device_id}: scenario {self.scenario.name} ended at {self.scenario.duration_s} s")
            t_s %= self.scenario.duration_s
        frames = self._world.frames(t_s, seq=self._seq, capture_ns=self._t0_ns + self._seq * period_ns)
        self._seq += 1
        return frames

    def close(self) -> None:
        if self._world is not None and self._thread == threading.get_ident():
            self._world.close()
        self._world = None
