"""Headless Chromium for the browser tests: the system's Debian chromium (no download), the
machine's safety flags, and a minimal Chrome DevTools Protocol client over one page's WebSocket."""

from __future__ import annotations

import asyncio
import base64
import json
import os
import re
import shutil
import subprocess
import tempfile
import time
import urllib.request

import cv2
import numpy as np
import pytest
import websockets

CHROMIUM = shutil.which("chromium") or shutil.which("chromium-browser")
_TMPDIRS: dict[int, str] = {}  # chromium pid -> its TMPDIR
FLAGS = ["--headless", "--no-sandbox", "--disable-gpu", "--disable-background-networking", "--no-first-run",
         "--host-resolver-rules=MAP * ~NOTFOUND , EXCLUDE 127.0.0.1",
         "--use-gl=angle", "--use-angle=swiftshader", "--enable-unsafe-swiftshader", "--remote-debugging-port=0"]
needs_chromium = pytest.mark.skipif(CHROMIUM is None, reason="Debian chromium is not installed (apt-get install chromium)")


class CDP:
    """A minimal Chrome DevTools Protocol client over one page's WebSocket."""

    def __init__(self, ws: websockets.ClientConnection, *, timeout_s: float = 30.0) -> None:
        self.ws, self.n, self.timeout_s = ws, 0, timeout_s

    async def __call__(self, method: str, timeout_s: float | None = None, **params: object) -> dict:
        self.n += 1
        await self.ws.send(json.dumps({"id": self.n, "method": method, "params": params}))
        while True:
            msg = json.loads(await asyncio.wait_for(self.ws.recv(), timeout_s or self.timeout_s))
            if msg.get("id") == self.n:
                if "error" in msg:
                    raise RuntimeError(f"CDP {method}: {msg['error']}")
                return msg["result"]

    async def eval(self, expr: str) -> object:
        res = await self(method="Runtime.evaluate", expression=expr, returnByValue=True, awaitPromise=True)
        if "exceptionDetails" in res:
            raise RuntimeError(f"page script failed: {res['exceptionDetails'].get('text')} "
                               f"{res['exceptionDetails'].get('exception', {}).get('description', '')}")
        return res["result"].get("value")

    async def wait_for(self, expr: str, *, timeout_s: float = 30.0, what: str = "") -> object:
        """Poll ``expr`` until it is truthy; its value, or an AssertionError naming ``what``."""
        deadline, failed = time.monotonic() + timeout_s, ""
        while time.monotonic() < deadline:
            try:
                value = await self.eval(expr)
            except RuntimeError as exc:  # e.g. no document.body while the page reloads
                value, failed = None, f" (last: {exc})"
            if value:
                return value
            await asyncio.sleep(0.2)
        raise AssertionError(f"not seen within {timeout_s:.0f} s: {what or expr}{failed}")

    async def screenshot(self) -> np.ndarray:
        # software WebGL on two loaded cores can take a long while to hand over a frame
        shot = await self("Page.captureScreenshot", timeout_s=120.0, format="png")
        return cv2.imdecode(np.frombuffer(base64.b64decode(shot["data"]), np.uint8), cv2.IMREAD_COLOR)

    async def viewport(self, width: int, height: int, *, mobile: bool = False, scale: float = 1.0) -> None:
        await self("Emulation.setDeviceMetricsOverride", width=width, height=height, deviceScaleFactor=scale,
                   mobile=mobile)

    async def goto(self, url: str, *, ready: str = "document.readyState === 'complete'") -> None:
        await self("Page.navigate", url=url)
        await asyncio.sleep(0.2)
        await self.wait_for(ready, what=f"page {url} loaded")


def launch(user_dir: str, *, width: int = 800, height: int = 600) -> tuple[subprocess.Popen, str]:
    """Start chromium; returns the process and the page's DevTools WebSocket URL."""
    # chromium puts its singleton socket in TMPDIR and leaves it there on SIGTERM: a directory of
    # our own that close() removes (short: a unix socket path has ~108 bytes, pytest's tmp is longer)
    tmp = tempfile.mkdtemp(prefix="gz-chromium-")
    proc = subprocess.Popen([CHROMIUM, *FLAGS, f"--window-size={width},{height}", f"--user-data-dir={user_dir}",
                             "about:blank"], stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True,
                            env={**os.environ, "TMPDIR": tmp})
    _TMPDIRS[proc.pid] = tmp
    deadline = time.monotonic() + 30.0
    said: list[str] = []
    while time.monotonic() < deadline:
        line = proc.stderr.readline()
        if not line and proc.poll() is not None:
            break
        if line.strip():
            said.append(line.rstrip())
        m = re.search(r"DevTools listening on ws://127\.0\.0\.1:(\d+)/", line)
        if m:
            tabs = json.load(urllib.request.urlopen(f"http://127.0.0.1:{m.group(1)}/json", timeout=10))
            return proc, next(t["webSocketDebuggerUrl"] for t in tabs if t["type"] == "page")
    close(proc)
    # installed but not starting is a failure (a skip here once hid a broken launch), with its words
    pytest.fail(f"{CHROMIUM} did not open a DevTools endpoint within 30 s (exit code {proc.returncode}); its stderr: "
                + " | ".join(ln for ln in said if "dbus" not in ln)[-1500:])


def close(proc: subprocess.Popen) -> None:
    """Stop the browser and remove its TMPDIR."""
    proc.terminate()
    try:
        proc.wait(timeout=10)
    except subprocess.TimeoutExpired:
        proc.kill()
        proc.wait()
    shutil.rmtree(_TMPDIRS.pop(proc.pid, ""), ignore_errors=True)


async def login(cdp: CDP, url: str, *, user: str, password: str) -> None:
    """Open ``url`` (the gate sends the browser to the login page) and log in there."""
    await cdp("Page.navigate", url=url)
    await cdp.wait_for("!!document.getElementById('password')", what="the login page")
    await cdp.eval(f"document.getElementById('username').value={json.dumps(user)};"
                   f"document.getElementById('password').value={json.dumps(password)};"
                   f"document.getElementById('login').click();1")
    await cdp.wait_for("!document.getElementById('password') && document.readyState === 'complete'",
                       what="logged in")
