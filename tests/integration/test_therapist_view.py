"""The therapist's view through one running service, in headless Chromium (issue 23).

The service runs in its own process on the live twin (the demo scenario, one 640x400 sensor
at 10 fps, gaze from the twin's true eyes: perception is not under test, everything after it
is the product's), with Zenoh, the store, uvicorn and the viser dashboard. Its only device is
wrapped in a :class:`~gazetable.drivers.fault.FaultDevice` that unplugs it on demand (a file
the test writes). One browser, logged in once, checks what a therapist would check: the live
panel names the target the bus publishes, by its label; its counters are the stored episodes;
a rename reaches the live tracker and the bus; a click corrects a decision and teaches the
child's prior; a banner names the unplugged sensor; and after two sessions the pages show one
trend point per session, the stored summary and downloads that open. Screenshots of every page
go to the test's temporary folder.
"""

from __future__ import annotations

import asyncio
import contextlib
import json
import sqlite3
import subprocess
import sys
import threading
import time
import types
from importlib import resources
from pathlib import Path
from typing import Any, Iterator

import cv2
import httpx
import pytest
import websockets
import zenoh

from tests import procs
from tests.integration.chromium import CDP, close, launch, login, needs_chromium

pytestmark = needs_chromium

TABLE = "tview"
CHILD = "C01"
FPS = 5.0
UNPLUG_S = 5.0

# The service as `gazetable run --gaze observation` builds it, its device wrapped for faults on demand.
LAUNCHER = r"""
import sys, threading, time
from importlib import resources
from pathlib import Path
from gazetable.cli.main import setup_logging
from gazetable.cli.run_cmd import serve
from gazetable.drivers.fault import FaultDevice
from gazetable.service.config import load_config

class Unpluggable(FaultDevice):
    def handle_cue(self, cue):  # the twin's child still reacts to cues through the wrapper
        self.inner.handle_cue(cue)

setup_logging("INFO")
cfg, trigger = load_config(Path(sys.argv[1])), Path(sys.argv[2])
devices = []

def wrap(dev):
    devices.append(Unpluggable(dev, device_id=dev.device_id))
    return devices[-1]

def watch():
    while not trigger.exists():
        time.sleep(0.05)
    for d in devices:
        d.inject("disconnect", duration_s=float(trigger.read_text()))

threading.Thread(target=watch, daemon=True).start()
sys.exit(serve(cfg, duration_s=float(sys.argv[3]), with_web=True, with_bus=True, gaze="observation",
               gaze_noise=0.0, wrap_device=wrap))
"""


class Bus:
    """What the service publishes: attention (with arrival times) and the newest objects message."""

    def __init__(self, endpoint: str) -> None:
        conf = zenoh.Config()
        conf.insert_json5("mode", '"client"')
        conf.insert_json5("connect/endpoints", json.dumps([endpoint]))
        conf.insert_json5("scouting/multicast/enabled", "false")
        self.session = zenoh.open(conf)
        self.lock = threading.Lock()
        self.attention: list[tuple[float, str]] = []
        self.objects: dict[str, str] = {}
        self._subs = [self.session.declare_subscriber(f"gazetable/{TABLE}/attention", self._on_attention),
                      self.session.declare_subscriber(f"gazetable/{TABLE}/objects", self._on_objects)]

    def _on_attention(self, sample: Any) -> None:
        msg = json.loads(sample.payload.to_bytes())
        with self.lock:
            self.attention.append((time.monotonic(), str(msg["map_target"])))
            del self.attention[:-600]

    def _on_objects(self, sample: Any) -> None:
        msg = json.loads(sample.payload.to_bytes())
        with self.lock:
            self.objects = {o["object_id"]: o["label"] for o in msg["objects"]}

    def stable_target(self, *, for_s: float) -> str | None:
        """The published target if it has not changed for ``for_s`` (and messages are flowing)."""
        now = time.monotonic()
        with self.lock:
            recent = [t for at, t in self.attention if now - at <= for_s]
            if not recent or now - self.attention[-1][0] > 0.5 or len(set(recent)) != 1:
                return None
            return recent[0]

    def label(self, target: str) -> str | None:
        with self.lock:
            return self.objects.get(target)

    def publish_cue(self, target: str, cue_id: str) -> None:
        self.session.put(f"gazetable/{TABLE}/cue", json.dumps(
            {"schema": "gazetable.cue/1", "t_ns": time.monotonic_ns(), "who": "robot", "target_id": target,
             "cue_id": cue_id}))

    def close(self) -> None:
        for s in self._subs:
            s.undeclare()
        self.session.close()


def _panel(expr: str) -> str:
    """``expr`` evaluated on the live panel (``d`` is its document: the page's, or the frame's in
    the dashboard); null until the panel shows."""
    return (f"(()=>{{const f=document.getElementById('gz-live-frame');const d=f?f.contentDocument:document;"
            f"if(!d||!d.getElementById('gz-now'))return null;return {expr}}})()")


def _scenario(tmp: Path) -> Path:
    """The demo scenario at the test's frame rate (the twin renders at the scenario's)."""
    text = (resources.files("gazetable.drivers.twin") / "scenarios" / "demo.toml").read_text(encoding="utf-8")
    assert "fps = 30.0" in text
    p = tmp / "demo_slow.toml"
    p.write_text(text.replace("fps = 30.0", f"fps = {FPS}"), encoding="utf-8")
    return p


@pytest.fixture(scope="module")
def svc(tmp_path_factory: pytest.TempPathFactory):
    tmp = tmp_path_factory.mktemp("therapist")
    web_port, z_port = procs.free_port(), procs.free_port()
    endpoint = f"tcp/127.0.0.1:{z_port}"
    cfg = tmp / "cfg.toml"
    cfg.write_text(f'table_id = "{TABLE}"\ndata_dir = "{tmp / "data"}"\n[zenoh]\nlisten = ["{endpoint}"]\n'
                   f'[web]\nport = {web_port}\n[session]\nchild_code = "{CHILD}"\n'
                   f'[[devices]]\nkind = "twin"\nname = "twin"\nscenario = "{_scenario(tmp)}"\n'
                   f'[[devices.streams]]\nsensor_id = "oak_child"\nrole = "child_depth"\nwidth = 640\nheight = 400\n'
                   f"fps = {FPS}\n", encoding="utf-8")
    log = (tmp / "service.log").open("w")
    proc = subprocess.Popen([sys.executable, "-c", LAUNCHER, str(cfg), str(tmp / "unplug"), "400"],
                            stdout=subprocess.PIPE, stderr=log, text=True, env=procs.child_env())
    bus = browser = loop = ws = None
    try:
        said = procs.read_until(proc, "one-time password", stream="stdout", timeout_s=120, keep_draining=True)
        password = said.split("one-time password")[1].split()[0]
        url = f"http://127.0.0.1:{web_port}/"
        bus = Bus(endpoint)
        browser, page_ws = launch(str(tmp / "chromium-profile"), width=1366, height=768)
        loop = asyncio.new_event_loop()
        ws = loop.run_until_complete(websockets.connect(page_ws, max_size=None))
        cdp = CDP(ws, timeout_s=120.0)  # the 3D dashboard in software WebGL holds a loaded browser's thread long
        loop.run_until_complete(cdp("Page.enable"))
        loop.run_until_complete(cdp.viewport(1366, 768))
        loop.run_until_complete(login(cdp, url + "ui/live", user="therapist", password=password))
        yield types.SimpleNamespace(url=url, password=password, cdp=cdp, run=loop.run_until_complete, bus=bus,
                                    db=tmp / "data" / "gazetable.db", log=tmp / "service.log", tmp=tmp, proc=proc)
    finally:
        if loop is not None:
            if ws is not None:
                loop.run_until_complete(ws.close())
            loop.close()
        if browser is not None:
            close(browser)
        if bus is not None:
            bus.close()
        procs.stop(proc, timeout_s=30)
        log.close()


def _db(svc: Any, sql: str, args: tuple = ()) -> list[tuple]:
    with sqlite3.connect(f"file:{svc.db}?mode=ro", uri=True, timeout=5) as db:
        return db.execute(sql, args).fetchall()


@contextlib.contextmanager
def _api(svc: Any) -> Iterator[httpx.Client]:
    """An API client logged in as the therapist (its own login session)."""
    with httpx.Client(base_url=svc.url, timeout=30.0) as c:
        r = c.post("/login", json={"username": "therapist", "password": svc.password})
        assert r.status_code == 200, r.text
        c.headers["X-CSRF-Token"] = r.json()["csrf_token"]
        yield c


def _shot(svc: Any, name: str) -> Path:
    path = svc.tmp / f"{name}.png"
    cv2.imwrite(str(path), svc.run(svc.cdp.screenshot()))
    return path


def _live(svc: Any) -> None:
    """The live panel page open and showing frames (the page the dashboard frames)."""
    cdp = svc.cdp
    if not svc.run(cdp.eval("location.pathname === '/ui/live'")):
        svc.run(cdp.goto(svc.url + "ui/live"))
    svc.run(cdp.wait_for(_panel("d.getElementById('gz-now').dataset.target"), timeout_s=60,
                         what="the live panel showing a target"))


def test_rename_reaches_the_live_tracker_and_the_bus_and_bad_labels_are_refused(svc):
    _live(svc)
    with _api(svc) as c:
        objs = {o["object_id"]: o for o in c.get("/objects").json()}
        assert {"red_box", "green_cup", "blue_ball"} <= set(objs), objs
        r = c.put("/objects/red_box/label", json={"label": "  red car  "})
        assert r.status_code == 200 and r.json()["label"] == "red car", r.text
        assert c.put("/objects/red_box/label", json={"label": "   "}).json()["detail"].startswith("label: empty")
        too_long = c.put("/objects/red_box/label", json={"label": "x" * 65})
        assert too_long.status_code == 422 and "64" in too_long.json()["detail"]
        taken = c.put("/objects/green_cup/label", json={"label": "Red Car"})
        assert taken.status_code == 409 and "already object red_box" in taken.json()["detail"]
    deadline = time.monotonic() + 15
    while svc.bus.label("red_box") != "red car" and time.monotonic() < deadline:
        time.sleep(0.2)
    assert svc.bus.label("red_box") == "red car", "the rename never reached the objects the service publishes"
    assert svc.bus.label("green_cup") == "green cup"
    deadline = time.monotonic() + 5  # the store commits queued rows within a second
    while not _db(svc, "SELECT 1 FROM labels") and time.monotonic() < deadline:
        time.sleep(0.2)
    assert _db(svc, "SELECT object_id, label FROM labels") == [("red_box", "red car")]


def _agreeing(svc: Any, n: int, *, timeout_s: float, settle_s: float) -> int:
    """Moments where the panel shows the published target by its published label, the bus
    staying on it meanwhile. The panel redraws twice a second (and a loaded browser is late), so
    it has ``settle_s`` to catch up; showing another target all that while fails."""
    agree, deadline = 0, time.monotonic() + timeout_s
    expr = _panel("[d.getElementById('gz-now').dataset.target, d.getElementById('gz-now').dataset.label]")
    while agree < n and time.monotonic() < deadline:
        target = svc.bus.stable_target(for_s=1.0)
        if target is None:
            time.sleep(0.2)
            continue
        want = [target, svc.bus.label(target) or {"robot": "the robot", "therapist": "the therapist",
                                                  "elsewhere": "elsewhere"}[target]]
        until, shown, moved = time.monotonic() + settle_s, None, False
        while time.monotonic() < until:
            shown = svc.run(svc.cdp.eval(expr))
            if svc.bus.stable_target(for_s=0.1) != target:
                moved = True  # the child looked elsewhere meanwhile: no verdict
                break
            if shown == want:
                break
            time.sleep(0.2)
        if moved:
            continue
        assert shown == want, f"the panel shows {shown} for {settle_s} s while the bus publishes {want}"
        agree += 1
        time.sleep(1.0)
    return agree


def test_live_label_is_the_published_targets_label(svc):
    _live(svc)
    assert _agreeing(svc, 3, timeout_s=60, settle_s=3.0) == 3, "fewer than 3 stable moments in 60 s"
    _shot(svc, "live")
    # the same panel framed in the 3D dashboard (which a loaded machine's software WebGL makes too
    # slow to follow frame by frame), readable on a laptop and on a tablet
    cdp = svc.cdp
    svc.run(cdp.goto(svc.url + "dashboard/"))
    svc.run(cdp.wait_for(_panel("d.getElementById('gz-now').dataset.target"), timeout_s=90,
                         what="the live panel framed in the dashboard"))
    shown = svc.run(cdp.eval(_panel("d.getElementById('gz-now').dataset.label")))
    with svc.bus.lock:
        published = set(svc.bus.objects.values())
    assert shown in published | {"the robot", "the therapist", "elsewhere"}, (shown, published)
    for w, h in ((1366, 768), (1024, 768)):
        svc.run(cdp.viewport(w, h))
        # [left, top, right, bottom] of the large label on the screen, and its font size, once the
        # dashboard has laid itself out for the new size (a loaded browser takes its time)
        box = svc.run(cdp.wait_for(_panel(
            f"(()=>{{const r=f.getBoundingClientRect(),l=d.getElementById('gz-now-label'),e=l.getBoundingClientRect();"
            f"const b=[r.left+e.left,r.top+e.top,r.left+e.right,r.top+e.bottom,parseFloat(getComputedStyle(l).fontSize)];"
            f"return b[0]>=0&&b[0]<b[2]&&b[2]<={w}&&b[1]>=0&&b[1]<b[3]&&b[3]<={h}?b:null}})()"),
            timeout_s=60, what=f"the large label inside a {w}x{h} view"))
        assert box[4] >= 28, f"'now looking at' is {box[4]} px at {w}x{h}"
        _shot(svc, f"dashboard-{w}x{h}")
    svc.run(cdp.viewport(1366, 768))
    svc.run(cdp.goto(svc.url + "ui/live"))


def test_counters_are_the_stored_episodes(svc):
    _live(svc)
    svc.bus.publish_cue("green_cup", "t1")
    sid = int(svc.run(svc.cdp.eval(_panel("d.getElementById('gz-live').dataset.session"))))
    deadline, last, stable = time.monotonic() + 40, None, 0
    while time.monotonic() < deadline:
        panel = svc.run(svc.cdp.eval(_panel("Object.assign({}, d.getElementById('gz-counters').dataset)")))
        rows = _db(svc, "SELECT kind, target, duration_s, success FROM episodes WHERE session_id=?", (sid,))
        eye = [r for r in rows if r[0] == "eye_contact"]
        ja = [r for r in rows if r[0] == "joint_attention"]
        looks: dict[str, int] = {}
        for r in rows:
            if r[0] == "fixation":
                looks[r[1]] = looks.get(r[1], 0) + 1
        stored = {"eyeContactBouts": str(len(eye)), "eyeContactS": f"{sum(r[2] for r in eye):.3f}",
                  "jaSuccess": str(sum(1 for r in ja if r[3])), "jaFailure": str(sum(1 for r in ja if not r[3])),
                  "looks": json.dumps(looks, sort_keys=True)}
        shown = {k: panel[k] for k in stored} if panel else None
        stable = stable + 1 if shown == stored and stored == last else 0
        last = stored
        if stable >= 2 and eye and ja:
            break
        time.sleep(0.7)
    assert stable >= 2, f"panel {shown} vs stored {stored}"
    assert eye and ja, f"the run had no eye contact or joint attention to count: {stored}"


def test_one_click_corrections_are_stored_with_the_user_and_teach_the_prior(svc):
    _live(svc)
    cdp = svc.cdp

    def samples() -> int:
        rows = _db(svc, "SELECT p.value_json FROM child_params p JOIN children c ON c.id=p.child_id "
                        "WHERE c.code=? AND p.key='object_prior'", (CHILD,))
        return len(json.loads(rows[0][0])["samples"]) if rows else 0

    before = samples()
    target = svc.run(cdp.eval(_panel("(()=>{const now=d.getElementById('gz-now').dataset.target;const b=[...d"
                                     ".querySelectorAll('[data-correct=was]')].find(b=>b.dataset.target!==now&&"
                                     "b.dataset.target.includes('_'));b.click();return b.dataset.target})()")))
    svc.run(cdp.wait_for(_panel("d.getElementById('gz-msg').className==='ok'"), what="the click's correction stored"))
    svc.run(cdp.eval(_panel("d.dispatchEvent(new KeyboardEvent('keydown',{key:'w'}))")))
    svc.run(cdp.wait_for(_panel("d.getElementById('gz-msg').textContent.startsWith('Stored: wrong')"),
                         what="the W key's correction stored"))
    rows = _db(svc, "SELECT kind, target, user, live FROM corrections ORDER BY id")
    assert rows[-2:] == [("was", target, "therapist", 1), ("wrong", None, "therapist", 1)], rows
    deadline = time.monotonic() + 15
    while samples() <= before and time.monotonic() < deadline:
        time.sleep(0.3)
    assert samples() == before + 1, "the correction naming an object did not reach the child's prior"
    svc.run(cdp.wait_for(_panel("d.getElementById('gz-counters').dataset.corrections === '2'"),
                         what="the panel counting both corrections"))


def test_banner_names_the_unplugged_sensor_and_goes_when_it_is_back(svc):
    _live(svc)
    (svc.tmp / "unplug").write_text(str(UNPLUG_S))
    text = svc.run(svc.cdp.wait_for(_panel("[...d.querySelectorAll('.alert')].map(a=>a.textContent).join(' | ')"
                                           ".match(/Depth unit oak_child (down|stalled) since \\d\\d:\\d\\d:\\d\\d/)"
                                           "?.[0]"), timeout_s=15, what="a banner naming oak_child"))
    _shot(svc, "dashboard-sensor-down")
    assert "oak_child" in text
    svc.run(svc.cdp.wait_for(_panel("![...d.querySelectorAll('.alert')].some(a=>a.textContent.includes('oak_child'))"),
                             timeout_s=3 * (UNPLUG_S + 2.0), what="the banner gone once oak_child is back"))


def test_sessions_summaries_pages_and_downloads(svc):
    cdp = svc.cdp
    with _api(svc) as c, _api(svc) as c2:
        first = c.get("/state").json()["session_id"]
        assert c.post(f"/sessions/{first}/stop").status_code == 200
        r = c.post("/sessions", json={"child_code": CHILD})
        assert r.status_code == 201, r.text
        second = r.json()["session_id"]
        out = c.post(f"/sessions/{first}/corrections", json={"kind": "was", "target": "robot", "t_s": 3600})
        assert out.status_code == 422 and "outside session" in out.json()["detail"], out.text
        past = c.post(f"/sessions/{first}/corrections", json={"kind": "wrong", "t_s": 2.0})
        assert past.status_code == 201, past.text
        time.sleep(4.0)
        # two therapists at once: both stored, in the order they arrived
        got: list[httpx.Response] = []
        threads = [threading.Thread(target=lambda cl=cl: got.append(cl.post(f"/sessions/{second}/corrections",
                                                                            json={"kind": "wrong"})))
                   for cl in (c, c2)]
        for t in threads:
            t.start()
        for t in threads:
            t.join()
        assert sorted(g.status_code for g in got) == [201, 201]
        ids = sorted(g.json()["id"] for g in got)
        assert [r[0] for r in _db(svc, "SELECT id FROM corrections WHERE session_id=? ORDER BY id", (second,))] == ids
        assert c.post(f"/sessions/{second}/stop").status_code == 200
    deadline = time.monotonic() + 60
    while len(_db(svc, "SELECT session_id FROM summaries WHERE session_id IN (?, ?)", (first, second))) < 2 \
            and time.monotonic() < deadline:
        time.sleep(0.5)
    log = svc.log.read_text()
    assert f"session {first} summary written" in log and f"session {second} summary written" in log

    svc.run(cdp.goto(svc.url + "ui/children"))
    row = svc.run(cdp.eval(f"[...document.querySelectorAll('#children tr')].map(r=>r.innerText)"
                           f".find(t=>t.startsWith('{CHILD}'))"))
    assert row and "\t2\t" in row, row
    _shot(svc, "children")

    svc.run(cdp.goto(svc.url + f"ui/children/{CHILD}"))
    points = svc.run(cdp.eval("[...document.querySelectorAll('figure[data-plot=\"Share of time\"] circle.pt')]"
                              ".map(p=>p.dataset.series+':'+p.dataset.session)"))
    assert sorted(points) == sorted(f"{g}:{s}" for g in ("robot", "therapist", "objects", "elsewhere")
                                    for s in (first, second)), points
    _shot(svc, "child")

    svc.run(cdp.goto(svc.url + f"ui/sessions/{first}"))
    assert svc.run(cdp.eval("!!document.getElementById('summary')")), "no stored summary on the session page"
    svc.run(cdp.wait_for("document.getElementById('summary').contentDocument?.body?.innerText"
                         "?.includes('Attention indices')", what="the summary framed in the page"))
    assert "wrong" in svc.run(cdp.eval("document.getElementById('corrections').innerText"))
    downloads = svc.run(cdp.eval("""Promise.all([...document.querySelectorAll('a.download')].map(async a=>{
        const r=await fetch(a.href);const b=new Uint8Array(await r.arrayBuffer());
        return [a.dataset.kind,r.status,r.headers.get('content-type'),new TextDecoder().decode(b.slice(0,12)),b.length]}))"""))
    kinds = {d[0]: d for d in downloads}
    assert set(kinds) == {"report", "pdf", "csv", "json", "dream"}, downloads
    assert all(d[1] == 200 and d[4] > 100 for d in downloads), downloads
    assert kinds["pdf"][3].startswith("%PDF") and kinds["pdf"][2] == "application/pdf"
    assert kinds["csv"][3].startswith("t_ns,") and kinds["report"][3].lower().startswith("<!doctype")
    assert kinds["json"][3].startswith("{") and kinds["dream"][3].startswith("{")
    _shot(svc, "session")

    # the page's own controls: an episode marked wrong with one click, a note through its form
    before = len(_db(svc, "SELECT id FROM corrections WHERE session_id=?", (first,)))
    svc.run(cdp.eval("document.querySelector('#episodes .ep-wrong').click();1"))
    svc.run(cdp.wait_for("document.readyState==='complete' && document.querySelectorAll('#corrections tr').length"
                         f" === {before + 2}", what="the episode's correction listed after the reload"))
    svc.run(cdp.eval("document.getElementById('note-text').value='calm, liked the red car';"
                     "document.querySelector('#add-note button').click();1"))
    svc.run(cdp.wait_for("document.body.innerText.includes('calm, liked the red car')", what="the note listed"))
    assert _db(svc, "SELECT user, text FROM notes WHERE session_id=?", (first,)) == [("therapist",
                                                                                    "calm, liked the red car")]
    # a child added from the children page
    svc.run(cdp.goto(svc.url + "ui/children"))
    svc.run(cdp.eval("document.getElementById('code').value='C02';document.querySelector('#add-child button')"
                     ".click();1"))
    svc.run(cdp.wait_for("location.pathname === '/ui/children/C02' && document.readyState==='complete'",
                         what="the new child's page"))
    assert "No sessions yet." in svc.run(cdp.eval("document.body.innerText"))
