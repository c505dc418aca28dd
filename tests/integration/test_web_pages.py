"""The therapist's pages through uvicorn on a real store, for the sessions that are hard to get
from a live run: one without data, one a crash interrupted, a child with a single session; and
the JSON routes behind them (corrections, notes, the PDF), all behind the login."""

from __future__ import annotations

import re
import types

import httpx
import pytest

from gazetable.cli.web_cmd import start_web
from gazetable.core.rig import default_rig
from gazetable.core.types import AttentionEstimate, GazeRay
from gazetable.service.store import open_store
from gazetable.web.summary import write_summary
from gazetable.web.storeview import StoreView

T0 = 5_000_000_000


@pytest.fixture(scope="module")
def site(tmp_path_factory):
    data = tmp_path_factory.mktemp("pages")
    store = open_store(data)
    crashed = store.start_session(child_code="ONE", start_ns=T0)
    for i in range(50):
        t = T0 + i * 100_000_000
        store.add_gaze(crashed, GazeRay(t, (-650.0, 0.0, 300.0), (1.0, 0.0, -0.2), 0.9, "face_left"))
        store.add_attention(crashed, AttentionEstimate(t, {"robot": 0.9}, "robot", 0.9, "face_left", 0.9))
    store.close()  # never ended: the next start finds it running, as after a crash
    store = open_store(data)
    assert store.recovered_sessions == [crashed]
    empty = store.start_session(child_code="TWO")
    store.end_session(empty)
    store.flush()
    write_summary(StoreView(store), empty)
    cfg = types.SimpleNamespace(data_dir=data, web=types.SimpleNamespace(host="127.0.0.1", port=0))
    lines: list[str] = []
    url, stop = start_web(cfg, store, lambda: {"session_id": None}, default_rig(), announce=lines.append)
    password = re.search(r"one-time password (\S+)", lines[0]).group(1)
    with httpx.Client(base_url=url, timeout=30.0) as c:
        r = c.post("/login", json={"username": "therapist", "password": password})
        c.headers["X-CSRF-Token"] = r.json()["csrf_token"]
        yield types.SimpleNamespace(c=c, url=url, store=store, crashed=crashed, empty=empty)
    stop()
    store.close()


def test_pages_need_the_login(site):
    with httpx.Client(base_url=site.url) as anon:
        for path in ("/ui/children", f"/ui/sessions/{site.crashed}", "/ui/live", "/ui/children/ONE"):
            r = anon.get(path, headers={"accept": "text/html"})
            assert r.status_code == 303 and r.headers["location"].startswith("/login?next="), path
        assert anon.post(f"/sessions/{site.crashed}/corrections", json={"kind": "wrong", "t_s": 1}).status_code == 401


def test_children_and_a_child_with_one_session(site):
    page = site.c.get("/ui/children").text
    assert ">ONE</a>" in page and ">TWO</a>" in page and "population gaze model" in page
    one = site.c.get("/ui/children/ONE").text
    assert "One session so far: the trends start with the next one." in one
    assert one.count('class="pt" data-series="robot"') == 1  # its one session's point
    assert site.c.get("/ui/children/NOBODY").status_code == 404


def test_an_interrupted_session_and_an_empty_one_say_so(site):
    crashed = site.c.get(f"/ui/sessions/{site.crashed}").text
    assert "Interrupted: the service stopped unexpectedly; the data up to then is kept." in crashed
    assert f'No summary stored for this session; <a href="/sessions/{site.crashed}/report">' in crashed
    empty = site.c.get(f"/ui/sessions/{site.empty}").text
    assert "No data was stored in this session." in empty and 'id="summary"' in empty
    assert 'data-kind="dream"' not in empty  # nothing to export as DREAM
    assert "No data was stored" in site.c.get(f"/ui/sessions/{site.empty}/summary").text
    assert site.c.get("/ui/sessions/999").status_code == 404
    pdf = site.c.get(f"/sessions/{site.crashed}/report.pdf")
    assert pdf.status_code == 200 and pdf.content.startswith(b"%PDF")
    assert site.c.get("/ui/live").status_code == 200 and "needs the dashboard" in site.c.get("/ui/live").text


def test_corrections_and_notes_through_the_api(site):
    c, sid = site.c, site.crashed
    bad = c.post(f"/sessions/{sid}/corrections", json={"kind": "was", "target": "robot", "t_s": 60.0})
    assert bad.status_code == 422 and "outside session" in bad.json()["detail"]
    assert c.post(f"/sessions/{sid}/corrections", json={"kind": "was", "t_s": 1.0}).json()["detail"] == \
        "target: 'was' needs the target the child looked at"
    assert c.post(f"/sessions/{sid}/corrections", json={"kind": "wrong"}).status_code == 422  # ended: say when
    ok = c.post(f"/sessions/{sid}/corrections", json={"kind": "was", "target": "therapist", "t_s": 2.0})
    assert ok.status_code == 201 and ok.json()["system_target"] == "robot" and ok.json()["user"] == "therapist"
    assert [x["id"] for x in c.get(f"/sessions/{sid}/corrections").json()] == [ok.json()["id"]]
    assert c.post(f"/sessions/{sid}/notes", json={"text": "   "}).status_code == 422
    assert c.post(f"/sessions/{sid}/notes", json={"text": "calm today"}).status_code == 201
    page = c.get(f"/ui/sessions/{sid}").text
    assert "calm today" in page
    assert "was therapist" in page  # the session stored no rig, so no label for the therapist: its id
    assert '<option value="therapist">' in page  # the rig's targets can always be named

