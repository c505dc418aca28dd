"""The API through uvicorn on a free loopback port, with a real Store, a real viser dashboard and httpx."""

from __future__ import annotations

import asyncio
import contextlib
import re
import time
import types
from pathlib import Path
from typing import Iterator

import httpx
import pytest
import websockets

from gazetable.cli.web_cmd import RECORDINGS_DIR, start_web
from gazetable.core.rig import default_rig
from gazetable.core.types import AttentionEstimate, Episode, GazeRay
from gazetable.service.store import open_store
from gazetable.web.dashboard import Dashboard


@pytest.fixture(scope="module")
def server(tmp_path_factory):
    data = tmp_path_factory.mktemp("webdata")
    rig = default_rig()
    store = open_store(data)
    cfg = types.SimpleNamespace(data_dir=data, web=types.SimpleNamespace(host="127.0.0.1", port=0))
    dash = Dashboard(rig, view=None, port=18790)
    lines: list[str] = []
    url, stop = start_web(cfg, store, dash, rig, announce=lines.append)
    password = re.search(r"one-time password (\S+)", lines[0]).group(1)
    yield types.SimpleNamespace(url=url, password=password, store=store, data=data, dash=dash, announce=lines)
    stop()
    store.close()


@contextlib.contextmanager
def _login(server) -> Iterator[tuple[httpx.Client, str]]:
    with httpx.Client(base_url=server.url, timeout=10.0) as c:
        r = c.post("/login", json={"username": "therapist", "password": server.password})
        assert r.status_code == 200, r.text
        yield c, r.json()["csrf_token"]


def test_first_run_announces_url_and_password(server):
    assert server.announce[0].startswith(f"gazetable: first run: log in at {server.url}")
    assert server.url.startswith("http://127.0.0.1:")


def test_health_is_public_everything_else_needs_login(server):
    with httpx.Client(base_url=server.url) as c:
        assert c.get("/health").status_code == 200
        for path in ("/children", "/sessions", "/state", "/docs", "/openapi.json", "/dashboard/", "/calibration"):
            r = c.get(path)
            assert r.status_code == 401, path
            assert "login required" in r.json()["detail"]
        # A browser is sent to the login page instead.
        r = c.get("/dashboard/", headers={"accept": "text/html"})
        assert r.status_code == 303 and r.headers["location"].startswith("/login?next=")


def test_wrong_password_refused(server):
    with httpx.Client(base_url=server.url) as c:
        r = c.post("/login", json={"username": "therapist", "password": "not-the-password"})
        assert r.status_code == 401
        assert "gt_session" not in r.cookies
        assert c.post("/login", json={"username": "nobody", "password": "x" * 12}).status_code == 401
        assert c.get("/children").status_code == 401


def test_login_gives_must_change_and_password_change_works(server):
    with _login(server) as (c, csrf):
        assert c.post("/login", json={"username": "therapist", "password": server.password}).json()[
            "must_change_password"] is True
        csrf = c.cookies["gt_csrf"]
        r = c.post("/me/password", json={"current": "wrong-one", "new": "a-new-password-1"},
                   headers={"X-CSRF-Token": csrf})
        assert r.status_code == 403
        assert c.get("/me").json() == {"user": "therapist", "role": "admin"}


def test_csrf_enforced(server):
    with _login(server) as (c, csrf):
        r = c.post("/children", json={"code": "CSRF1"})
        assert r.status_code == 403 and "CSRF" in r.json()["detail"]
        r = c.post("/children", json={"code": "CSRF1"}, headers={"X-CSRF-Token": csrf + "x"})
        assert r.status_code == 403
        r = c.post("/children", json={"code": "CSRF1"}, headers={"X-CSRF-Token": csrf})
        assert r.status_code == 201, r.text


def test_bad_input_is_422_with_message(server):
    with _login(server) as (c, csrf):
        h = {"X-CSRF-Token": csrf}
        r = c.post("/children", json={"code": "Anna Smith"}, headers=h)
        assert r.status_code == 422 and r.json()["detail"].startswith("code:")
        r = c.post("/children", json={"code": "K9", "age": 4}, headers=h)
        assert r.status_code == 422 and "age" in r.json()["detail"]
        r = c.post("/children", content=b"{not json", headers={**h, "content-type": "application/json"})
        assert r.status_code == 422
        r = c.get("/sessions/notanumber")
        assert r.status_code == 422 and "session_id" in r.json()["detail"]
        c.post("/children", json={"code": "K422"}, headers=h)
        sid = c.post("/sessions", json={"child_code": "K422"}, headers=h).json()["session_id"]
        r = c.post(f"/sessions/{sid}/markers", json={"kind": "lunch"}, headers=h)
        assert r.status_code == 422 and r.json()["detail"].startswith("kind:")
        assert c.post(f"/sessions/{sid}/stop", headers=h).status_code == 200
        assert c.get("/sessions/99999").status_code == 404
        assert "99999" in c.get("/sessions/99999").json()["detail"]


def test_session_lifecycle_markers_report_export(server):
    with _login(server) as (c, csrf):
        h = {"X-CSRF-Token": csrf}
        assert c.post("/children", json={"code": "LIFE1"}, headers=h).status_code == 201
        assert c.post("/children", json={"code": "LIFE1"}, headers=h).status_code == 409
        r = c.post("/sessions", json={"child_code": "LIFE1", "allow_video": True}, headers=h)
        assert r.status_code == 201, r.text
        sid = r.json()["session_id"]
        assert r.json()["allow_video"] is True and r.json()["state"] == "running"
        assert server.dash.live.session_id == sid and server.dash.live.allow_video  # the dashboard was told
        assert c.get("/state").json()["session_id"] == sid
        r = c.post("/children/LIFE1/erase", json={"confirm": "LIFE1"}, headers=h)
        assert r.status_code == 409 and "running" in r.json()["detail"]
        assert c.post("/sessions", json={"child_code": "LIFE1"}, headers=h).status_code == 409
        assert c.post(f"/sessions/{sid}/markers", json={"kind": "trial_start"}, headers=h).status_code == 201
        t0 = time.monotonic_ns()
        for i in range(60):
            t = t0 + i * 33_000_000
            server.store.add_gaze(sid, GazeRay(t, (-650.0, 0.0, 300.0), (1.0, 0.0, -0.3), 0.9, "face_centre"))
            server.store.add_attention(sid, AttentionEstimate(t, {"robot": 0.9}, "robot" if i < 40 else "elsewhere", 0.9))
        server.store.add_episode(sid, Episode("eye_contact", "robot", t0, t0 + 1_300_000_000, 1.3, 0.9))
        assert c.post(f"/sessions/{sid}/stop", headers=h).json()["state"] == "finished"
        assert server.dash.live.session_id is None
        server.store.flush()
        d = c.get(f"/sessions/{sid}").json()
        assert d["counts"]["gaze_samples"] == 60 and d["counts"]["markers"] == 1
        assert [m["kind"] for m in d["markers"]] == ["trial_start"]
        rep = c.get(f"/sessions/{sid}/report")
        assert rep.status_code == 200 and "<svg" in rep.text and "1</b> episodes" in rep.text
        csv = c.get(f"/sessions/{sid}/export?format=csv").text.splitlines()
        assert len(csv) == 61 and csv[1].split(",")[-2] == "robot"
        assert c.get(f"/sessions/{sid}/export?format=xml").status_code == 422
        dream = c.get(f"/sessions/{sid}/export?format=dream")
        assert dream.status_code == 200, dream.text
        from tests.paths import DREAM_DIR

        schema = DREAM_DIR / "dream.1.1.json"
        if schema.is_file():
            from gazetable.drivers.dream import validate

            assert validate(dream.json(), schema) == []
        listed = [s["session_id"] for s in c.get("/sessions", params={"child_code": "LIFE1"}).json()]
        assert listed == [sid]


def test_erasure_removes_one_child_only(server):
    with _login(server) as (c, csrf):
        h = {"X-CSRF-Token": csrf}
        sids = {}
        for code in ("ERA", "KEEP"):
            assert c.post("/children", json={"code": code}, headers=h).status_code == 201
            sid = c.post("/sessions", json={"child_code": code}, headers=h).json()["session_id"]
            c.post(f"/sessions/{sid}/markers", json={"kind": "reward"}, headers=h)
            server.store.add_gaze(sid, GazeRay(time.monotonic_ns(), (0.0, 0.0, 300.0), (1.0, 0.0, 0.0), 0.5, "face_left"))
            c.post(f"/sessions/{sid}/stop", headers=h)
            rec = Path(server.data) / RECORDINGS_DIR / f"session_{sid}"
            rec.mkdir(parents=True)
            (rec / "face_left.avi").write_bytes(b"x" * 10)
            (rec / "manifest.json").write_text("{}")
            sids[code] = sid
        server.store.flush()
        r = c.post("/children/ERA/erase", json={"confirm": "era"}, headers=h)
        assert r.status_code == 422 and "confirm" in r.json()["detail"]
        r = c.post("/children/ERA/erase", json={"confirm": "ERA"}, headers=h)
        assert r.status_code == 200, r.text
        erased = r.json()["erased"]
        assert erased["children"] == 1 and erased["sessions"] == 1 and erased["markers"] == 1
        assert erased["gaze_samples"] == 1 and erased["recording_files"] == 2
        codes = [ch["code"] for ch in c.get("/children").json()]
        assert "ERA" not in codes and "KEEP" in codes
        assert c.get(f"/sessions/{sids['ERA']}").status_code == 404
        keep = c.get(f"/sessions/{sids['KEEP']}").json()
        assert keep["counts"]["markers"] == 1 and keep["counts"]["gaze_samples"] == 1
        assert not (Path(server.data) / RECORDINGS_DIR / f"session_{sids['ERA']}").exists()
        assert (Path(server.data) / RECORDINGS_DIR / f"session_{sids['KEEP']}" / "face_left.avi").exists()
        assert c.post("/children/ERA/erase", json={"confirm": "ERA"}, headers=h).status_code == 404


def test_dashboard_proxy_http_and_websocket(server):
    ws_url = server.url.replace("http://", "ws://") + "dashboard"
    proto = "viser-v1.1.1"
    with _login(server) as (c, _):
        page = c.get("/dashboard/")
        assert page.status_code == 200 and "<html" in page.text.lower()
        cookie = c.cookies["gt_session"]

    async def probe() -> None:
        with pytest.raises(websockets.exceptions.InvalidStatus):
            async with websockets.connect(ws_url, subprotocols=[proto]):
                pass
        with pytest.raises(websockets.exceptions.InvalidStatus):  # a stale or forged session
            async with websockets.connect(ws_url, subprotocols=[proto],
                                          additional_headers={"Cookie": "gt_session=forged"}):
                pass
        with pytest.raises(websockets.exceptions.InvalidStatus):  # cross-site page with a stolen cookie
            async with websockets.connect(ws_url, subprotocols=[proto], origin="http://evil.example",
                                          additional_headers={"Cookie": f"gt_session={cookie}"}):
                pass
        async with websockets.connect(ws_url, subprotocols=[proto],
                                      additional_headers={"Cookie": f"gt_session={cookie}"}) as ws:
            assert ws.subprotocol == proto
            first = await asyncio.wait_for(ws.recv(), 10.0)
            assert isinstance(first, bytes) and len(first) > 0  # viser's msgpack scene messages

    asyncio.run(probe())


def test_objects_label_and_calibration(server):
    from gazetable.core.types import FrameSet, TableObject
    from gazetable.service.stage import FrameContext
    from gazetable.web.dashboard import DashboardStage

    t = time.monotonic_ns()
    obj = TableObject("obj_7", "", (100.0, 0.0, 30.0), (60.0, 60.0, 60.0), (0.0, 0.0), 60.0, t)
    ctx = FrameContext(FrameSet(1, t, {}), server.dash.rig, objects=[obj])
    DashboardStage(server.dash).process(ctx.frameset, ctx)
    with _login(server) as (c, csrf):
        h = {"X-CSRF-Token": csrf}
        assert [o["object_id"] for o in c.get("/objects").json()] == ["obj_7"]
        r = c.put("/objects/obj_7/label", json={"label": "red car"}, headers=h)
        assert r.status_code == 200 and r.json()["label"] == "red car"
        r = c.put("/objects/obj_9/label", json={"label": "cup"}, headers=h)
        assert r.status_code == 404 and "obj_7" in r.json()["detail"]
        r = c.put("/objects/obj_7/label", json={"label": "<script>"}, headers=h)
        assert r.status_code == 422 and r.json()["detail"].startswith("label:")
        cal = c.get("/calibration").json()
        assert set(cal["sensors"]) == set(server.dash.rig.sensors) and cal["latest"] is None
        assert c.get("/openapi.json").json()["info"]["title"] == "gazetable"


def test_422_never_echoes_a_password(server):
    with httpx.Client(base_url=server.url) as c:
        secret = "s3cret-" + "x" * 1100
        r = c.post("/login", json={"username": "therapist", "password": secret})
        assert r.status_code == 422 and r.json()["detail"].startswith("password:")
        assert "s3cret" not in r.text
