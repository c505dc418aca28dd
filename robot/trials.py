"""Joint-attention trials with least-to-most prompting, driven over the bus.

For each cue: ``trial_start`` marker, then per help level a ``cue`` + ``prompt`` marker and the
level's sentence, and a wait for gazetable's ``joint_attention`` episode for that cue. Success:
praise and a ``reward`` marker (which teaches gazetable's per-child prior); failure: next level.
The levels (verbal, then colour and side, then "look at me" first) come from the TOML script.
"""

from __future__ import annotations

import csv
import logging
import queue
import string
import time
import tomllib
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from gazetable.robot.bus import RobotBus
from gazetable.robot.speech import Speaker

logger = logging.getLogger(__name__)
OBJECTS_WAIT_S = 5.0
COLOUR_WORDS = frozenset({"white", "grey", "gray", "black", "red", "orange", "yellow", "green", "cyan", "blue",
                          "purple", "pink", "brown"})


class TrialScriptError(ValueError):
    """A trial script that cannot be used; names the file and field."""


@dataclass(frozen=True, slots=True)
class Level:
    name: str
    prompt: str
    eye_contact_first: bool = False


@dataclass(frozen=True, slots=True)
class TrialScript:
    cues: tuple[str, ...]
    levels: tuple[Level, ...]
    praise: tuple[str, ...]
    timeout_s: float = 6.0
    eye_contact_timeout_s: float = 4.0
    pause_s: float = 1.0
    look_at_me: str = "Look at me."


@dataclass(slots=True)
class TrialResult:
    trial: int
    cue_target: str
    level_reached: int
    level_name: str
    success: bool
    latency_s: float | None
    prompts: int
    cue_ids: list[str] = field(default_factory=list)


def load_script(path: str | Path) -> TrialScript:
    p = Path(path)
    try:
        d = tomllib.loads(p.read_text(encoding="utf-8"))
    except OSError as exc:
        raise TrialScriptError(f"{p}: cannot read: {exc.strerror}") from None
    except tomllib.TOMLDecodeError as exc:
        raise TrialScriptError(f"{p}: not valid TOML: {exc}") from None
    cues = d.get("cues")
    if not isinstance(cues, list) or not cues or not all(isinstance(c, dict) and isinstance(c.get("target"), str)
                                                         for c in cues):
        raise TrialScriptError(f"{p}: cues: expected [[cues]] tables each with target = \"id or label\"")
    levels_d = d.get("levels")
    if not isinstance(levels_d, list) or not levels_d:
        raise TrialScriptError(f"{p}: levels: expected [[levels]] tables (least to most help)")
    levels = []
    for i, lv in enumerate(levels_d):
        if not isinstance(lv, dict) or not isinstance(lv.get("prompt"), str):
            raise TrialScriptError(f"{p}: levels[{i}].prompt: missing")
        levels.append(Level(str(lv.get("name", f"level{i + 1}")), lv["prompt"], bool(lv.get("eye_contact_first", False))))
    fields = {"label", "colour", "side", "target"}
    for i, lv in enumerate(levels):  # a typo in a placeholder must fail here, not mid-session
        used = {f for _, f, _, _ in string.Formatter().parse(lv.prompt) if f is not None}
        if used - fields:
            raise TrialScriptError(f"{p}: levels[{i}].prompt: unknown placeholder(s) {sorted(used - fields)}; "
                                   f"use {sorted(fields)}")
    s = d.get("settings", {})
    try:
        return TrialScript(tuple(c["target"] for c in cues), tuple(levels), tuple(s.get("praise", ["Well done!"])),
                           float(s.get("timeout_s", 6.0)), float(s.get("eye_contact_timeout_s", 4.0)),
                           float(s.get("pause_s", 1.0)), str(s.get("look_at_me", "Look at me.")))
    except (TypeError, ValueError) as exc:
        raise TrialScriptError(f"{p}: settings: {exc}") from None


def describe(target: str, objects: dict[str, dict[str, Any]]) -> dict[str, str]:
    """Words for prompts: label, colour and side (from the child's view: +y is the child's left)."""
    obj = objects.get(target) or next((o for o in objects.values() if o.get("label") == target), None)
    if obj is None:
        return {"label": target, "colour": "", "side": "", "target": target}
    label = str(obj.get("label") or target)
    # gazetable's default labels are "[size] colour shape..."; a therapist's ("teddy") has no colour
    colour = next((w for w in label.lower().split() if w in COLOUR_WORDS), label)
    y = float(obj.get("centroid_mm", [0, 0, 0])[1])
    side = "left" if y > 60 else "right" if y < -60 else "middle"
    return {"label": label, "colour": colour, "side": side, "target": obj["object_id"]}


class TrialRunner:
    def __init__(self, bus: RobotBus, speaker: Speaker, script: TrialScript, *, log_csv: Path | None = None) -> None:
        self.bus = bus
        self.speaker = speaker
        self.script = script
        self.log_csv = log_csv
        self._episodes: queue.Queue[dict[str, Any]] = queue.Queue()
        bus.on("episodes", self._episodes.put)

    def _marker(self, kind: str, target: str | None, note: str = "") -> None:
        self.bus.publish("marker", {"schema": "gazetable.marker/1", "t_ns": time.monotonic_ns(), "kind": kind,
                                    "source": "bus", "note": note, "target_id": target})

    def _wait_episode(self, *, kind: str, timeout_s: float, cue_id: str | None = None,
                      target: str | None = None) -> dict[str, Any] | None:
        end = time.monotonic() + timeout_s
        while (left := end - time.monotonic()) > 0:
            try:
                ep = self._episodes.get(timeout=left)
            except queue.Empty:
                break
            if ep.get("kind") != kind:
                continue
            if cue_id is not None and ep.get("cue_id") != cue_id:
                continue
            if target is not None and ep.get("target") != target:
                continue
            return ep
        return None

    def run_trial(self, n: int, cue_target: str) -> TrialResult:
        words = describe(cue_target, self.bus.objects)
        tid = words["target"]
        while not self._episodes.empty():  # episodes from before this trial do not count
            self._episodes.get_nowait()
        self._marker("trial_start", tid, f"trial {n}")
        result = TrialResult(n, tid, 0, "", False, None, 0)
        for i, level in enumerate(self.script.levels, start=1):
            result.level_reached, result.level_name = i, level.name
            if level.eye_contact_first:
                self.speaker.say(self.script.look_at_me, urgent=True, repeat=True)
                self._wait_episode(kind="eye_contact", timeout_s=self.script.eye_contact_timeout_s)
            cue_id = f"t{n}-l{i}-{time.monotonic_ns() % 10**9}"
            result.cue_ids.append(cue_id)
            self.bus.publish("cue", {"schema": "gazetable.cue/1", "t_ns": time.monotonic_ns(), "who": "robot",
                                     "target_id": tid, "cue_id": cue_id})
            self._marker("prompt", tid, level.name)
            result.prompts += 1
            self.speaker.say(level.prompt.format(**words), urgent=True, repeat=True)
            ep = self._wait_episode(kind="joint_attention", cue_id=cue_id, timeout_s=self.script.timeout_s)
            if ep is not None and ep.get("success"):
                result.success, result.latency_s = True, ep.get("latency_s")
                self.speaker.say(self.script.praise[(n - 1) % len(self.script.praise)], urgent=True, repeat=True)
                self._marker("reward", tid, level.name)
                break
        self._marker("trial_end", tid, "success" if result.success else "failure")
        lat = f"{result.latency_s:.3f}s" if result.latency_s is not None else "-"
        print(f"trial {n}: cue={tid} level={result.level_reached} ({result.level_name}) "
              f"success={result.success} latency={lat}", flush=True)
        return result

    def wait_objects(self, timeout_s: float) -> bool:
        """Wait for the first object list: prompts name the object's colour and side from it."""
        end = time.monotonic() + timeout_s
        while not self.bus.objects and time.monotonic() < end:
            time.sleep(0.05)
        if not self.bus.objects:
            logger.warning("no object list from gazetable within %.1f s; prompts use the cue targets' names", timeout_s)
        return bool(self.bus.objects)

    def run(self) -> list[TrialResult]:
        self.wait_objects(OBJECTS_WAIT_S)
        results: list[TrialResult] = []
        try:
            for n, target in enumerate(self.script.cues, start=1):
                results.append(self.run_trial(n, target))
                time.sleep(self.script.pause_s)
        finally:  # interrupted (Ctrl-C, SIGTERM): the trials done so far are still logged
            if self.log_csv is not None:
                write_log(results, self.log_csv)
        return results


def write_log(results: list[TrialResult], path: Path) -> None:
    with open(path, "w", newline="", encoding="utf-8") as f:
        w = csv.writer(f)
        w.writerow(["trial", "cue_target", "level_reached", "level_name", "success", "latency_s", "prompts"])
        for r in results:
            w.writerow([r.trial, r.cue_target, r.level_reached, r.level_name, int(r.success),
                        "" if r.latency_s is None else f"{r.latency_s:.4f}", r.prompts])
