"""Swagger UI and ReDoc work offline: every script, stylesheet and icon they reference is served
by our own server (behind the login), none points off-host, and headless Chromium with every
host but 127.0.0.1 unresolvable renders the API's operations."""

from __future__ import annotations

import asyncio
import re
import types
from typing import Iterator
from urllib.parse import urljoin, urlsplit

import httpx
import pytest
import websockets

from gazetable.cli.web_cmd import start_web
from gazetable.core.rig import default_rig
from gazetable.service.store import open_store
from tests.integration.chromium import CDP, CHROMIUM, close, launch

# src=/href= attributes, and quoted absolute or root-relative URLs inside the inline script.
_ATTR_URL = re.compile(r"""(?:src|href)\s*=\s*["']([^"']+)["']""", re.I)
_SCRIPT_URL = re.compile(r"""["']((?:https?:)?//[^"'\s]+|/[A-Za-z0-9_\-./]+)["']""")


@pytest.fixture(scope="module")
def server(tmp_path_factory: pytest.TempPathFactory) -> Iterator[types.SimpleNamespace]:
    data = tmp_path_factory.mktemp("docsdata")
    store = open_store(data)
    cfg = types.SimpleNamespace(data_dir=data, web=types.SimpleNamespace(host="127.0.0.1", port=0))
    lines: list[str] = []
    url, stop = start_web(cfg, store, lambda: {}, default_rig(), announce=lines.append)
    password = re.search(r"one-time password (\S+)", lines[0]).group(1)  # type: ignore[union-attr]
    yield types.SimpleNamespace(url=url, password=password)
    stop()
    store.close()


@pytest.fixture()
def client(server: types.SimpleNamespace) -> Iterator[httpx.Client]:
    with httpx.Client(base_url=server.url, timeout=10.0) as c:
        r = c.post("/login", json={"username": "therapist", "password": server.password})
        assert r.status_code == 200, r.text
        yield c


def _referenced_urls(page: str, base: str) -> list[str]:
    found = set(_ATTR_URL.findall(page)) | set(_SCRIPT_URL.findall(page))
    return sorted(urljoin(base, u) for u in found)


@pytest.mark.parametrize("path", ["/docs", "/redoc"])
def test_docs_pages_reference_only_our_server(server: types.SimpleNamespace, client: httpx.Client,
                                              path: str) -> None:
    page = client.get(path)
    assert page.status_code == 200 and page.headers["content-type"].startswith("text/html")
    urls = _referenced_urls(page.text, server.url + path.lstrip("/"))
    ours = urlsplit(server.url).netloc
    assert [u for u in urls if urlsplit(u).netloc != ours] == [], "a docs page points off-host"
    assert "cdn." not in page.text and "fonts.googleapis" not in page.text
    scripts = [u for u in urls if u.endswith(".js")]
    assert scripts, f"no script found in {path}: the URL scan proves nothing"
    assert any(u.endswith("/openapi.json") for u in urls)
    for u in urls:
        if u.endswith("/oauth2-redirect"):
            continue  # only opened by an OAuth2 flow; checked below
        r = client.get(u)
        assert r.status_code == 200, u
        if u.endswith(".js"):
            assert r.headers["content-type"].startswith("text/javascript")
            assert len(r.content) > 500_000, f"{u} is not the full bundle"
        elif u.endswith(".css"):
            assert r.headers["content-type"].startswith("text/css") and b".swagger-ui" in r.content
    assert client.get("/docs/oauth2-redirect").status_code == 200


def test_openapi_is_31_and_bundle_renders_it(client: httpx.Client) -> None:
    spec = client.get("/openapi.json").json()
    assert spec["openapi"].startswith("3.1")
    bundle = client.get("/docs/assets/swagger-ui-bundle.js").text
    # Swagger UI below 5 refuses OpenAPI 3.1 ("does not specify a valid version field").
    assert "oas31" in bundle.lower() or "OpenAPI 3.1" in bundle


def test_docs_and_assets_need_login(server: types.SimpleNamespace) -> None:
    with httpx.Client(base_url=server.url, timeout=10.0) as c:
        for path in ("/docs", "/redoc", "/docs/assets/swagger-ui-bundle.js", "/docs/assets/swagger-ui.css"):
            assert c.get(path).status_code == 401, path
        r = c.get("/docs", headers={"accept": "text/html"})
        assert r.status_code == 303 and r.headers["location"] == "/login?next=/docs"


def test_only_known_assets_are_served(client: httpx.Client) -> None:
    for name in ("index.html", "..%2F..%2Fpyproject.toml", "swagger-ui-bundle.js.map", "core.py"):
        assert client.get(f"/docs/assets/{name}").status_code == 404, name


@pytest.mark.skipif(CHROMIUM is None, reason="Debian chromium is not installed (apt-get install chromium)")
def test_chromium_renders_swagger_ui_offline(server: types.SimpleNamespace, client: httpx.Client,
                                            tmp_path) -> None:  # type: ignore[no-untyped-def]
    # The browser gets the session cookie of an API login (the login form itself is driven by
    # test_web_browser and test_therapist_view); every other host is unresolvable for it (--host-resolver-rules).
    cookies = [{"name": name, "value": value, "url": server.url}
               for name, value in client.cookies.items()]
    proc, page_ws = launch(str(tmp_path / "chromium-profile"))

    async def drive() -> tuple[str, int, str, list[str]]:
        async with websockets.connect(page_ws, max_size=None) as ws:
            cdp = CDP(ws)
            await cdp("Page.enable")
            await cdp("Network.enable")
            await cdp("Network.setCookies", cookies=cookies)
            await cdp("Page.navigate", url=server.url + "docs")
            ops = 0
            for _ in range(300):  # software rendering on a busy machine: up to 30 s
                await asyncio.sleep(0.1)
                ops = int(await cdp.eval("document.querySelectorAll('.opblock').length") or 0)
                if ops > 0:
                    break
            title = str(await cdp.eval("(document.querySelector('.swagger-ui .info .title')||{}).textContent||''"))
            href = str(await cdp.eval("location.href"))
            loaded = await cdp.eval("performance.getEntriesByType('resource').map(e => e.name)")
            return href, ops, title, list(loaded or [])

    try:
        href, ops, title, loaded = asyncio.run(drive())
    finally:
        close(proc)
    assert href == server.url + "docs", f"not back on /docs after login: {href}"
    assert ops >= 10, f"Swagger UI rendered {ops} operations (title {title!r})"
    assert "gazetable" in title
    ours = urlsplit(server.url).netloc
    assert loaded and all(urlsplit(u).netloc == ours for u in loaded), loaded
