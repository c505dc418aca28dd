"""A running ``gazetable demo`` seen from outside: nothing but the logged-in proxy reaches viser.

One demo process (a replayed five-sensor session) serves every check: its listening sockets are
read from its own process table and each gets a viser handshake without a login; a page from
another loopback origin in headless Chromium opens WebSockets to viser's port and to the proxy;
a ``ShareUrlRequest`` goes through the logged-in proxy.
"""

from __future__ import annotations

import asyncio
import base64
import contextlib
import http.server
import json
import re
import threading
import time
import types
from typing import Iterator

import httpx
import pytest
import websockets

from tests.netprobe import (VISER_SUBPROTOCOL, Listener, admin_sweep, camera_message, decode_viser_frame,
                            handshake_bytes, listening_sockets, logged_in, login_burst, proxy_frames, running_demo,
                            viser_message)

PROBE_S = 2.0


@pytest.fixture(scope="module")
def demo(five_sensor_session, tmp_path_factory) -> Iterator[types.SimpleNamespace]:
    with running_demo(five_sensor_session, tmp_path_factory.mktemp("secdemo")) as d:
        yield d
    assert d.exit_code == 0, d.out.text()[-3000:]


def _login(demo: types.SimpleNamespace, user: str = "therapist",
           password: str | None = None) -> contextlib.AbstractContextManager[httpx.Client]:
    return logged_in(demo.url, user, password or demo.password)


def _viser_listener(demo: types.SimpleNamespace) -> Listener:
    others = [s for s in listening_sockets(demo.proc.pid) if s.port not in (demo.web_port, demo.zenoh_port)]
    assert len(others) == 1, f"expected viser's port beside the web and Zenoh ports, found {others}"
    return others[0]


def _proxy(demo: types.SimpleNamespace) -> Listener:
    return Listener("tcp", "127.0.0.1", demo.web_port)


def test_every_listening_socket_refuses_a_viser_handshake_without_login(demo):
    sockets = listening_sockets(demo.proc.pid)
    ports = {s.port for s in sockets}
    assert {demo.web_port, demo.zenoh_port} <= ports and len(sockets) >= 3, sockets
    assert all(s.host in ("127.0.0.1", "::1") for s in sockets if s.kind != "unix"), sockets

    async def probe() -> dict[str, int]:
        got = {}
        for s in sockets:
            for origin in (None, "http://127.0.0.1:1"):
                got[f"{s} origin={origin}"] = await handshake_bytes(s, seconds=PROBE_S, origin=origin)
        return got

    got = asyncio.run(probe())
    assert not any(got.values()), f"scene bytes without a login: {got}"
    # the same probe does receive the scene through the proxy with a login (it can fail)
    with _login(demo) as c:
        cookie = c.cookies["gt_session"]
    seen = asyncio.run(handshake_bytes(Listener("tcp", "127.0.0.1", demo.web_port), seconds=PROBE_S,
                                       headers={"Cookie": f"gt_session={cookie}"}, path="/dashboard"))
    assert seen > 1000
    said = "viser port: refused a request (only the API's proxy may connect) from 127.0.0.1 (no upstream secret)"
    demo.out.wait_for(said)
    assert demo.out.text().count(said) == 1, "logged once per peer"


def test_nothing_the_demo_says_names_viser_s_port(demo):
    viser_port = _viser_listener(demo).port
    text = demo.out.text()
    assert not re.search(rf"(?<!\d){viser_port}(?!\d)", text), f"viser's port {viser_port} is advertised: {text[-3000:]}"
    assert "ws://" not in text


def _panel(frames: list[bytes]) -> dict[str, str]:
    """uuid by label of the dashboard's text and number fields and buttons, from viser's own messages."""
    uuids = {}
    for f in frames:
        for m in decode_viser_frame(f):
            if m["type"] in ("GuiTextMessage", "GuiButtonMessage", "GuiNumberMessage"):
                uuids[m["props"]["label"]] = m["uuid"]
    return uuids


def _through_proxy(demo, cookie: str, send: list[bytes], *, seconds: float) -> list[bytes]:
    return asyncio.run(proxy_frames(demo.url, cookie, send, seconds=seconds))


def test_share_url_request_through_the_proxy_opens_no_tunnel(demo):
    with _login(demo) as c:
        cookie = c.cookies["gt_session"]
    mark = len(demo.out.text())
    frames = _through_proxy(demo, cookie, [camera_message(), viser_message("ShareUrlRequest")], seconds=PROBE_S)
    assert frames, "the logged-in proxy gave no scene: the probe proves nothing"
    demo.out.wait_for("dashboard proxy: dropped a client message from 127.0.0.1 (ShareUrlRequest)", after=mark)
    later = demo.out.text()[mark:]
    assert "Share URL" not in later and "share-URL" not in later, later  # viser never saw it
    assert not any(m["type"] == "ShareUrlUpdated" for f in frames for m in decode_viser_frame(f))


_ATTACK_PAGE = """<!doctype html><html><body><script>
const frames = {frames}.map(b => Uint8Array.from(atob(b), c => c.charCodeAt(0)));
window.results = {{}};
function attack(name, url) {{
  const r = window.results[name] = {{opened: false, bytes: 0, closed: false}};
  const ws = new WebSocket(url, ["{proto}"]);
  ws.binaryType = "arraybuffer";
  ws.onopen = () => {{ r.opened = true; for (const f of frames) ws.send(f); }};
  ws.onmessage = (e) => {{ r.bytes += e.data.byteLength || e.data.length || 0; }};
  ws.onclose = () => {{ r.closed = true; }};
}}
attack("viser", "ws://127.0.0.1:{viser_port}/");
attack("proxy", "ws://127.0.0.1:{web_port}/dashboard");
</script></body></html>"""


def _serve_page(html: str) -> tuple[http.server.ThreadingHTTPServer, str]:
    class Page(http.server.BaseHTTPRequestHandler):
        def do_GET(self) -> None:  # noqa: N802 (http.server's name)
            body = html.encode()
            self.send_response(200)
            self.send_header("content-type", "text/html")
            self.send_header("content-length", str(len(body)))
            self.end_headers()
            self.wfile.write(body)

        def log_message(self, *_: object) -> None:
            pass

    srv = http.server.ThreadingHTTPServer(("127.0.0.1", 0), Page)
    threading.Thread(target=srv.serve_forever, daemon=True).start()
    return srv, f"http://127.0.0.1:{srv.server_address[1]}/"


def _sessions_of(c: httpx.Client, code: str) -> list[dict]:
    return c.get("/sessions", params={"child_code": code}).json()


def test_page_of_another_origin_in_chromium_receives_nothing_and_presses_nothing(demo, tmp_path):
    from tests.integration.chromium import CDP, CHROMIUM, login
    from tests.integration.chromium import close as _close
    from tests.integration.chromium import launch as _launch

    if CHROMIUM is None:
        pytest.skip("Debian chromium is not installed (apt-get install chromium)")
    viser_port = _viser_listener(demo).port
    with _login(demo) as c:
        cookie = c.cookies["gt_session"]
        assert c.post("/children", json={"code": "XO1"}).status_code in (201, 409)
        for s in c.get("/sessions").json():
            if s["state"] == "running":
                assert c.post(f"/sessions/{s['session_id']}/stop").status_code == 200
        panel = _panel(_through_proxy(demo, cookie, [camera_message()], seconds=PROBE_S))
        press = [camera_message(), viser_message("GuiUpdateMessage", uuid=panel["Child code"], updates={"value": "XO1"}),
                 viser_message("GuiUpdateMessage", uuid=panel["Start session"], updates={"value": True})]
        # The same frames through the proxy with a login do start a session: the attack can fail.
        _through_proxy(demo, cookie, press, seconds=PROBE_S)
        (control,) = _sessions_of(c, "XO1")
        assert control["state"] == "running"
        assert c.post(f"/sessions/{control['session_id']}/stop").status_code == 200

        page = _ATTACK_PAGE.format(frames=json.dumps([base64.b64encode(f).decode() for f in press]),
                                   proto=VISER_SUBPROTOCOL, viser_port=viser_port, web_port=demo.web_port)
        srv, page_url = _serve_page(page)
        proc, page_ws = _launch(str(tmp_path / "chromium-profile"))
        mark = len(demo.out.text())

        async def drive() -> dict:
            async with websockets.connect(page_ws, max_size=None) as ws:
                cdp = CDP(ws)
                await cdp("Page.enable")
                await login(cdp, demo.url + "login", user="therapist", password=demo.password)  # the browser holds the cookie now
                for _ in range(100):
                    if "/dashboard/" in str(await cdp.eval("location.href")):
                        break
                    await asyncio.sleep(0.1)
                await cdp("Page.navigate", url=page_url)
                for _ in range(150):
                    res = await cdp.eval("JSON.stringify(window.results || {})")
                    done = json.loads(res or "{}")
                    if len(done) == 2 and all(r["closed"] for r in done.values()):
                        break
                    await asyncio.sleep(0.1)
                await asyncio.sleep(PROBE_S)  # anything pressed would have started a session by now
                return json.loads(await cdp.eval("JSON.stringify(window.results)"))

        try:
            results = asyncio.run(drive())
        finally:
            _close(proc)
            srv.shutdown()
        assert results == {"viser": {"opened": False, "bytes": 0, "closed": True},
                           "proxy": {"opened": False, "bytes": 0, "closed": True}}, results
        assert [s["state"] for s in _sessions_of(c, "XO1")] == ["finished"], "the page started a session"
    said = demo.out.text()[mark:]
    assert "web: refused a WebSocket to /dashboard from 127.0.0.1 (cross-origin)" in said, said  # cookie sent


ANA = ("ana", "ana's own long password")


@pytest.fixture(scope="module")
def ana(demo) -> tuple[str, str]:
    """A therapist account, made by the first-run admin through the API."""
    with _login(demo) as admin:
        r = admin.post("/users", json={"name": ANA[0], "password": ANA[1]})
        assert r.status_code == 201, r.text
        assert r.json()["one_time_password"] is None
        assert admin.post("/users", json={"name": ANA[0]}).status_code == 409
    return ANA


def test_every_admin_route_refuses_a_therapist_and_admits_an_admin(demo, ana):
    with _login(demo) as admin, _login(demo, *ana) as therapist:
        assert therapist.get("/me").json() == {"user": "ana", "role": "therapist"}
        sweep = admin_sweep(admin, therapist)
        assert {("POST", "/children/{code}/erase"), ("GET", "/users"), ("POST", "/users"),
                ("PUT", "/users/{name}/role"), ("POST", "/users/{name}/password"), ("DELETE", "/users/{name}"),
                ("GET", "/export"), ("GET", "/audit"), ("GET", "/admin/audit"), ("GET", "/admin/security"),
                ("GET", "/doctor")} <= sweep["admin_ops"]
        assert sweep["refused_therapist"] == sweep["admin_ops"]  # no more, no fewer
        assert sweep["refused_admin"] == set()
        r = therapist.get("/users")
        assert r.status_code == 403 and r.json()["detail"] == "admin role needed ('ana' is a therapist)"
        assert therapist.get("/me").status_code == 200  # the sweep left the therapist logged in


def test_password_change_ends_the_other_logins_and_their_dashboard(demo, ana):
    with _login(demo, *ana) as here, _login(demo, *ana) as there:
        cookie = there.cookies["gt_session"]

        async def change_while_open() -> float:
            ws_url = demo.url.replace("http://", "ws://") + "dashboard"
            async with websockets.connect(ws_url, subprotocols=[VISER_SUBPROTOCOL], max_size=None,
                                          additional_headers={"Cookie": f"gt_session={cookie}"}) as ws:
                await ws.send(camera_message())
                await asyncio.wait_for(ws.recv(), 10.0)
                r = await asyncio.to_thread(here.post, "/me/password", json={"current": ana[1], "new": "ana"})
                assert r.status_code == 422, r.text  # too short
                r = await asyncio.to_thread(here.post, "/me/password",
                                            json={"current": ana[1], "new": "Ana" + " " * 9})
                assert r.status_code == 422 and "must not be the user name" in r.json()["detail"], r.text
                r = await asyncio.to_thread(here.post, "/me/password", json={"current": ana[1], "new": ana[1] + "!"})
                assert r.status_code == 200, r.text
                assert int(re.search(r"(\d+) other login", r.json()["detail"]).group(1)) >= 1  # `there` at least
                t0 = time.monotonic()
                with pytest.raises(websockets.exceptions.ConnectionClosed):
                    while True:  # recheck every 1 s; 3 s is the 3x margin
                        await asyncio.wait_for(ws.recv(), 3.0)
                return time.monotonic() - t0

        closed_after_s = asyncio.run(change_while_open())
        assert closed_after_s < 3.0
        assert there.get("/me").status_code == 401
        assert here.get("/me").json()["user"] == "ana"  # the login that changed it stays
        r = here.post("/me/password", json={"current": ana[1] + "!", "new": ana[1]})
        assert r.status_code == 200, r.text


def _cli(demo, *args: str) -> types.SimpleNamespace:
    """A command in this process beside the running demo (it reads the store read-only)."""
    from typer.testing import CliRunner

    from gazetable.cli.main import app

    r = CliRunner().invoke(app, [*args, "--config", str(demo.config)])
    return types.SimpleNamespace(returncode=r.exit_code, stdout=r.stdout, stderr=r.stderr)


def test_audit_rows_of_a_scripted_day(demo, ana, tmp_path):
    code = "DAY1"
    with _login(demo, *ana) as ther, _login(demo) as admin:
        for s in ther.get("/sessions").json():
            if s["state"] == "running":
                assert ther.post(f"/sessions/{s['session_id']}/stop").status_code == 200
        assert ther.post("/children", json={"code": code, "note": "likes trains"}).status_code == 201
        sid = ther.post("/sessions", json={"child_code": code}).json()["session_id"]
        assert ther.post(f"/sessions/{sid}/markers", json={"kind": "trial_start"}).status_code == 201
        assert ther.post(f"/sessions/{sid}/stop").status_code == 200
        assert ther.get(f"/sessions/{sid}").status_code == 200
        assert ther.get(f"/sessions/{sid}/report").status_code == 200
        assert ther.get(f"/sessions/{sid}/export", params={"format": "csv"}).status_code == 200
        assert ther.get("/sessions/999999").status_code == 404  # nothing viewed, nothing logged
        assert ther.post(f"/children/{code}/erase", json={"confirm": code}).status_code == 403
        # the admin replays it in the dashboard: the replay's row names who has the dashboard open
        cookie = admin.cookies["gt_session"]
        panel = _panel(_through_proxy(demo, cookie, [camera_message()], seconds=PROBE_S))
        _through_proxy(demo, cookie, [
            camera_message(), viser_message("GuiUpdateMessage", uuid=panel["Session id"], updates={"value": sid}),
            viser_message("GuiUpdateMessage", uuid=panel["Load session"], updates={"value": True})], seconds=PROBE_S)
        r = _cli(demo, "report", str(sid), "--out", str(tmp_path / "r.html"))
        assert r.returncode == 0, r.stderr
        before_export = admin.get("/audit", params={"limit": 1}).json()[0]["id"]
        export = admin.get("/export")
        assert export.status_code == 200 and any(x["session"]["session_id"] == sid for x in export.json()["sessions"])
        assert admin.post(f"/children/{code}/erase", json={"confirm": code}).status_code == 200
        rows = admin.get("/audit", params={"child": code}).json()
        page = admin.get("/admin/audit", params={"child": code})
        later = [x for x in admin.get("/audit").json() if x["id"] > before_export]
    got = [(x["who"], x["action"], x["session_id"], x["detail"]) for x in rows]
    local = next((x["who"] for x in rows if x["who"].startswith("local:")), "local:?")
    assert len(got) == 6 and got[:5] == [
        ("ana", "viewed_session", sid, ""), ("ana", "viewed_report", sid, ""), ("ana", "exported", sid, "csv"),
        ("therapist", "viewed_session", sid, "dashboard replay"),
        (local, "viewed_report", sid, "gazetable report --out r.html")], got
    who, action, session, detail = got[5]
    assert (who, action, session) == ("therapist", "erased", None), got
    assert re.fullmatch(r"([a-z_]+ \d+)(, [a-z_]+ \d+)*", detail) and "sessions 1" in detail and "markers 1" in detail
    assert all("trains" not in str(x) for x in rows)  # the erasure left no data of the child
    assert [(x["who"], x["action"]) for x in later] == [("therapist", "exported_all"), ("therapist", "erased")]
    assert page.status_code == 200 and page.text.count("<tr>") == 7 and "dashboard replay" in page.text
    out = _cli(demo, "audit", "--child", code)
    assert out.returncode == 0 and len(out.stdout.splitlines()) == 6 and "\terased\t" in out.stdout, out
    out = _cli(demo, "audit", "--since", "2999-01-01")
    assert out.returncode == 0 and out.stdout == "" and "no audit rows since 2999-01-01" in out.stderr
    out = _cli(demo, "audit", "--since", "last week")
    assert out.returncode == 2 and "--since: 'last week' is not a date" in out.stderr
    with _login(demo) as admin:
        accounts = [x["detail"] for x in admin.get("/audit").json() if x["action"] == "account_changed"]
    assert "account ana (therapist) created" in accounts


def test_a_burst_from_one_address_is_slowed_and_the_right_password_still_works(demo, ana):
    """Last in this module: it leaves 127.0.0.1 with failed logins on record."""
    burst = login_burst(demo.url, attempts=12)  # 12 names, 12 X-Forwarded-For values, one address
    assert [r.status_code for r in burst] == [401] * 10 + [429, 429], [r.status_code for r in burst]
    retry_s = int(burst[-1].headers["retry-after"])
    assert 1 <= retry_s <= 2 and "from this address" in burst[-1].json()["detail"]
    with httpx.Client(base_url=demo.url, timeout=10.0) as c:
        assert c.post("/login", json={"username": ana[0], "password": ana[1]}).status_code == 429
        time.sleep(retry_s)
        r = c.post("/login", json={"username": ana[0], "password": ana[1]})
        assert r.status_code == 200, r.text
    demo.out.wait_for("login: 10 failed logins from 127.0.0.1 within 300 s (10 user name(s))")
    assert demo.out.text().count("login: refused a login as") == 1  # once per address and reason
    with _login(demo) as admin:  # everything refused in this module was counted
        counts = admin.get("/admin/security").json()
    assert counts["login"]["address backoff"] == 3, counts
    assert counts["viser port"]["no upstream secret"] >= 3 and counts["web"]["cross-origin"] >= 1, counts
    assert counts["dashboard proxy"]["ShareUrlRequest"] == 1 and counts["web"]["no login"] >= 2, counts
