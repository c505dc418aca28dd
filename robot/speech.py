"""Speech back ends (print, espeak-ng, any command) and a rate-limited, never-overlapping speaker."""

from __future__ import annotations

import logging
import queue
import shlex
import shutil
import subprocess
import threading
import time
from pathlib import Path
from typing import Protocol

logger = logging.getLogger(__name__)


class SpeechBackend(Protocol):
    def say(self, text: str) -> None:
        """Speak ``text``; returns when it has been spoken."""


class PrintSpeech:
    def __init__(self, *, prefix: str = "robot says: ") -> None:
        self.prefix = prefix
        self.spoken: list[str] = []

    def say(self, text: str) -> None:
        self.spoken.append(text)
        print(f"{self.prefix}{text}", flush=True)


class CommandSpeech:
    """Runs a command template per sentence: ``{text}`` and ``{n}`` (running number) are filled in."""

    def __init__(self, template: str, *, timeout_s: float = 30.0) -> None:
        self.template = template
        self.timeout_s = timeout_s
        self.count = 0

    def say(self, text: str) -> None:
        self.count += 1
        args = [a.replace("{text}", text).replace("{n}", f"{self.count:04d}") for a in shlex.split(self.template)]
        proc = subprocess.run(args, capture_output=True, text=True, timeout=self.timeout_s)
        if proc.returncode != 0:
            logger.warning("speech command %s failed: %s", args[0], proc.stderr.strip()[:200])


class EspeakSpeech(CommandSpeech):
    """espeak-ng; with ``wav_dir`` each sentence goes to ``NNNN.wav`` there (``-w``) instead of audio."""

    def __init__(self, *, voice: str = "en", wav_dir: Path | None = None, speed_wpm: int = 150) -> None:
        exe = shutil.which("espeak-ng")
        if exe is None:
            raise FileNotFoundError("espeak-ng is not installed")
        self.wav_dir = wav_dir
        out = ""
        if wav_dir is not None:
            wav_dir.mkdir(parents=True, exist_ok=True)
            out = f" -w {shlex.quote(str(wav_dir))}/{{n}}.wav"
        super().__init__(f"{exe} -v {voice} -s {speed_wpm}{out} {{text}}")


def make_backend(kind: str, *, voice: str = "en", wav_dir: Path | None = None,
                 command: str | None = None) -> SpeechBackend:
    """``print`` | ``espeak`` | ``command``; espeak falls back to print with one warning."""
    if kind == "espeak":
        try:
            return EspeakSpeech(voice=voice, wav_dir=wav_dir)
        except FileNotFoundError:
            logger.warning("espeak-ng not found; speaking by printing instead")
            return PrintSpeech()
    if kind == "command":
        if not command:
            raise ValueError("speech back end 'command' needs --speech-command with {text}")
        return CommandSpeech(command)
    if kind == "print":
        return PrintSpeech()
    raise ValueError(f"unknown speech back end {kind!r} (print, espeak, command)")


class Speaker:
    """One sentence at a time on its own thread; the same sentence not again within ``repeat_s``."""

    def __init__(self, backend: SpeechBackend, *, repeat_s: float = 10.0, quiet: bool = False) -> None:
        self.backend = backend
        self.repeat_s = repeat_s
        self.quiet = quiet
        self._last: dict[str, float] = {}
        self._q: queue.Queue[str | None] = queue.Queue(maxsize=8)
        self._busy = threading.Event()
        self._thread = threading.Thread(target=self._run, name="robot-speech", daemon=True)
        self._thread.start()
        self.suppressed = 0

    def say(self, text: str, *, urgent: bool = False, repeat: bool = False) -> bool:
        """Queue a sentence; False when rate-limited, quiet, or already talking (non-urgent).

        ``repeat=True`` skips the same-sentence window: a trial's prompt or praise must be said
        every trial even when the previous trial said the same words seconds ago.
        """
        now = time.monotonic()
        if self.quiet or not text:
            return False
        if not repeat and now - self._last.get(text, -1e9) < self.repeat_s:
            self.suppressed += 1
            return False
        if not urgent and (self._busy.is_set() or not self._q.empty()):
            self.suppressed += 1  # never talk over itself: captions wait for no one
            return False
        self._last[text] = now
        try:
            self._q.put_nowait(text)
        except queue.Full:
            self.suppressed += 1
            return False
        return True

    def wait_idle(self, timeout_s: float = 30.0) -> None:
        end = time.monotonic() + timeout_s
        while (self._busy.is_set() or not self._q.empty()) and time.monotonic() < end:
            time.sleep(0.01)

    def _run(self) -> None:
        while True:
            text = self._q.get()
            if text is None:
                return
            self._busy.set()
            logger.info("saying: %s", text)  # the record of what was said, whatever the back end
            try:
                self.backend.say(text)
            except Exception as exc:  # a broken speech back end must not stop the client
                logger.warning("speech failed: %s", exc)
            finally:
                self._busy.clear()

    def close(self) -> None:
        self.wait_idle(timeout_s=10.0)
        self._q.put(None)
        self._thread.join(timeout=5.0)
