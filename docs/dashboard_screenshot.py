"""Take the README's dashboard screenshot (docs/img/dashboard.png) of `gazetable demo`.

Runs ``gazetable demo --replay`` on the pre-rendered twin ``demo`` session (rendered once into
the data directory's twin cache) with a fresh data directory, logs in as the first-run
``therapist`` in headless Chromium (the flags and the DevTools client of
tests/integration/test_web_browser.py), waits until the scene has settled with the pipeline's
gaze and objects drawn, and writes the screenshot::

    .venv/bin/python docs/dashboard_screenshot.py [--out docs/img/dashboard.png] [--wait-s 25]
"""

from __future__ import annotations

import os

os.environ["DEPTHAI_PROTOCOL"] = "usb"
os.environ["DEPTHAI_TELEMETRY"] = "0"

import argparse  # noqa: E402
import asyncio  # noqa: E402
import re  # noqa: E402
import subprocess  # noqa: E402
import sys  # noqa: E402
import tempfile  # noqa: E402
import time  # noqa: E402
from pathlib import Path  # noqa: E402

import cv2  # noqa: E402
import numpy as np  # noqa: E402
import websockets  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
from tests.integration.chromium import CDP, close, launch, login  # noqa: E402
from tests.procs import free_port  # noqa: E402

W, H = 800, 600


def demo_session() -> Path:
    from gazetable.core.rig import default_rig
    from gazetable.drivers.twin.session import cached_session

    return cached_session("demo", rig=default_rig(), seed=0, seconds=20.0, fps=30.0)


async def shoot(url: str, password: str, *, wait_s: float, profile: str) -> np.ndarray:
    proc, page_ws = launch(profile, width=W, height=H)
    try:
        async with websockets.connect(page_ws, max_size=None) as ws:
            cdp = CDP(ws, timeout_s=180.0)  # software WebGL on a loaded machine draws slowly
            await cdp("Page.enable")
            await cdp.viewport(W, H)
            await login(cdp, url + "dashboard/", user="therapist", password=password)
            await asyncio.sleep(wait_s)  # software WebGL fades the scene in; the pipeline fills it
            for _ in range(60):  # a moment when a camera tracks the face and attention has a target
                text = str(await cdp.eval("document.body.innerText"))
                if re.search(r"face_\w+ tracks", text) and "Looking at: elsewhere" not in text:
                    break
                await asyncio.sleep(1.0)
            # viser's notice that WebGL runs in software (no GPU here) would cover the scene
            await cdp.eval("document.querySelectorAll('.mantine-Notification-closeButton, "
                           ".mantine-Notification-root button').forEach(b => b.click()); 1")
            await asyncio.sleep(2.0)
            return await cdp.screenshot()
    finally:
        close(proc)


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", default=str(ROOT / "docs" / "img" / "dashboard.png"))
    ap.add_argument("--wait-s", type=float, default=25.0, help="seconds after the login before the screenshot")
    a = ap.parse_args()
    from gazetable.core.models import default_data_dir

    session = demo_session()
    with tempfile.TemporaryDirectory(prefix="gt_shot_") as tmp:
        data = Path(tmp) / "data"
        data.mkdir()
        (data / "models").symlink_to(default_data_dir() / "models")
        config = Path(tmp) / "config.toml"  # free loopback ports: other runs may hold the defaults
        config.write_text(f'data_dir = "{data}"\n[web]\nport = {free_port()}\n'
                          f'[zenoh]\nlisten = ["tcp/127.0.0.1:{free_port()}"]\n')
        env = dict(os.environ, PYTHONUNBUFFERED="1")
        demo = subprocess.Popen([sys.executable, "-m", "gazetable", "demo", "--replay", str(session), "--config",
                                 str(config), "--seconds", str(a.wait_s + 90)], env=env, stdout=subprocess.PIPE,
                                stderr=subprocess.DEVNULL, text=True)
        try:
            line, deadline = "", time.monotonic() + 120
            while "one-time password" not in line and time.monotonic() < deadline and demo.poll() is None:
                line = demo.stdout.readline()
            m = re.search(r"log in at (\S+) as 'therapist' with one-time password (\S+)", line)
            if m is None:
                raise SystemExit(f"gazetable demo did not print its URL and password (exit {demo.poll()})")
            img = asyncio.run(shoot(m.group(1), m.group(2), wait_s=a.wait_s, profile=str(Path(tmp) / "chromium")))
        finally:
            demo.terminate()
            demo.wait(30)
    cv2.imwrite(a.out, img)
    print(f"wrote {a.out} ({img.shape[1]}x{img.shape[0]})")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
