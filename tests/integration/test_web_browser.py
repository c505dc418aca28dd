"""Headless Chromium logs in, loads the proxied dashboard, and the screenshot shows the scene.

The check is geometric: an object of the scene (the current gaze target, drawn in the target
green) is projected through the browser's own camera (which viser reports back to the server)
and the screenshot must be that green at the projected pixel, and not green far from it.
"""

from __future__ import annotations

import asyncio
import re
import time
import types

import cv2
import numpy as np
import viser.transforms as vtf
import websockets

from gazetable.cli.web_cmd import start_web
from gazetable.core.rig import default_rig
from gazetable.core.types import AttentionEstimate, FrameSet, GazeRay, SensorHealth, TableObject
from gazetable.service.stage import FrameContext
from gazetable.service.store import open_store
from gazetable.web.dashboard import Dashboard, DashboardStage
from gazetable.web.palette import rgb
from tests.integration.chromium import CDP, close, launch, login, needs_chromium

W, H = 800, 600


def _twin_object() -> tuple[TableObject, tuple[tuple[float, float, float], tuple[float, float, float]], np.ndarray]:
    """The demo scenario's blue ball as the pipeline would report it, a camera looking past it
    (so it projects off-centre), and a point low on its face toward the camera (below its label)."""
    from gazetable.drivers.twin.scenario import load_scenario

    spec = next(o for o in load_scenario("demo", rig=default_rig()).objects if o.object_id == "blue_ball")
    size = np.asarray(spec.size_mm, float)
    centre = np.asarray(spec.position_mm, float) + np.array([0.0, 0.0, size[2] / 2])
    obj = TableObject(spec.object_id, "blue ball", tuple(centre), tuple(size), (0.0, 0.0), float(size.max()), 0)
    eye = centre + np.array([450.0, -600.0, 450.0])
    look = centre + np.array([-120.0, 90.0, -centre[2]])
    toward = (eye - centre)[:2] / np.linalg.norm((eye - centre)[:2])
    point = centre + np.array([*(toward * size[0] / 2 * 0.9), -size[2] * 0.3])
    return obj, (tuple(eye), tuple(look)), point


OBJECT, CAMERA_MM, CHECK_POINT_MM = _twin_object()

pytestmark = needs_chromium


def _project(cam, point_mm: np.ndarray) -> tuple[int, int]:
    """Pixel of a table point through the browser's camera (viser reports OpenCV-convention poses)."""
    R = vtf.SO3(np.asarray(cam.wxyz)).as_matrix()
    p = R.T @ (point_mm / 1000.0 - np.asarray(cam.position))
    f = (cam.image_height / 2.0) / np.tan(cam.fov / 2.0)
    return int(round(cam.image_width / 2.0 + f * p[0] / p[2])), int(round(cam.image_height / 2.0 + f * p[1] / p[2]))


def test_chromium_sees_target_object_at_projected_pixel(tmp_path):
    rig = default_rig()
    store = open_store(tmp_path / "data")
    cfg = types.SimpleNamespace(data_dir=tmp_path / "data", web=types.SimpleNamespace(host="127.0.0.1", port=0))
    dash = Dashboard(rig, port=18890, initial_camera_mm=CAMERA_MM)
    lines: list[str] = []
    url, stop = start_web(cfg, store, dash, rig, announce=lines.append)
    password = re.search(r"one-time password (\S+)", lines[0]).group(1)
    t = time.monotonic_ns()
    ctx = FrameContext(FrameSet(1, t, {}), rig, objects=[OBJECT],
                       attention=AttentionEstimate(t, {OBJECT.object_id: 0.95, "elsewhere": 0.05}, OBJECT.object_id, 0.95),
                       gaze=GazeRay(t, (-650.0, 0.0, 300.0), (0.83, 0.11, -0.22), 0.9, "face_centre"),
                       health={"face_centre": SensorHealth("face_centre", "ok", 30.0, 0, 0, 0.01)})
    DashboardStage(dash).process(ctx.frameset, ctx)
    proc, page_ws = launch(str(tmp_path / "chromium-profile"), width=W, height=H)

    async def drive() -> tuple[np.ndarray, str, object]:
        async with websockets.connect(page_ws, max_size=None) as ws:
            cdp = CDP(ws)
            await cdp("Page.enable")
            await cdp("Emulation.setDeviceMetricsOverride", width=W, height=H, deviceScaleFactor=1, mobile=False)
            await login(cdp, url + "dashboard/", user="therapist", password=password)  # via the login page
            for _ in range(300):  # wait for viser's client to connect and report its camera
                clients = dash.server.get_clients()
                if clients and next(iter(clients.values())).camera.image_width > 0:
                    break
                await asyncio.sleep(0.1)
            href = str(await cdp.eval("location.href"))
            # Software WebGL on a busy machine is slow and viser fades the scene in: shoot until
            # two screenshots a second apart agree and the scene is drawn (two blank pages before
            # the first frame also agree: a CI run under load shot the empty background)
            img, prev = None, None
            for _ in range(40):
                await asyncio.sleep(1.0)
                img = await cdp.screenshot()
                drawn = float(np.mean(np.any(np.abs(img.astype(int) - img[0, 0].astype(int)) > 30, axis=2))) > 0.01
                if prev is not None and drawn and float(np.mean(np.abs(img.astype(int) - prev))) < 0.5:
                    break
                prev = img.astype(int)
            clients = dash.server.get_clients()
            cam = next(iter(clients.values())).camera if clients else None
            return img, href, cam

    try:
        img, href, cam = asyncio.run(drive())
    finally:
        close(proc)
        stop()
        store.close()
    cv2.imwrite(str(tmp_path / "dashboard.png"), img)
    assert href.startswith(url + "dashboard/"), f"not on the dashboard after login: {href}"
    assert cam is not None, "the viser client never connected through the proxy"
    assert (cam.image_width, cam.image_height) == (W, H)
    u, v = _project(cam, CHECK_POINT_MM)
    assert 0 <= u < W and 0 <= v < H, f"object projects outside the view at {(u, v)}"
    patch = img[v - 3:v + 4, u - 3:u + 4].reshape(-1, 3).astype(np.uint8)  # BGR
    want = dash.scene.colours()[OBJECT.object_id]
    # Lit, so not exactly the palette colour, but its hue and clearly saturated.
    assert _is_hue(np.median(patch, axis=0), want), (
        f"pixel {(u, v)} is BGR {np.median(patch, axis=0)}, not the target's colour {want} "
        f"(camera at {cam.position}, fov {cam.fov:.3f})")
    far = img[v + 150 if v < H - 160 else v - 150, u - 250 if u > 260 else u + 250]
    assert not _is_hue(far, want), "the target's colour far from the object: the check proves nothing"


def _is_hue(bgr: np.ndarray, hex_colour: str, *, tol: int = 8) -> bool:
    """Whether a pixel has the hue of ``hex_colour`` (OpenCV hue, 0-180) and is clearly coloured."""
    r, g, b = rgb(hex_colour)
    want = cv2.cvtColor(np.uint8([[[b, g, r]]]), cv2.COLOR_BGR2HSV)[0, 0].astype(int)
    got = cv2.cvtColor(np.uint8([[np.clip(bgr, 0, 255)]]), cv2.COLOR_BGR2HSV)[0, 0].astype(int)
    dh = min(abs(got[0] - want[0]), 180 - abs(got[0] - want[0]))
    return dh <= tol and got[1] > 120
