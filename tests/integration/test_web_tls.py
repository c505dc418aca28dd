"""HTTPS: uvicorn serves ``[web] tls_cert``/``tls_key`` (a trustme test CA), cookies are Secure;
``gazetable config check`` refuses a non-loopback host without TLS unless behind a proxy; the
nginx block of docs/OPERATIONS.md fronts the service (login, dashboard WebSocket, client address)."""

from __future__ import annotations

import asyncio
import logging
import re
import shutil
import ssl
import subprocess
import time
import types
from pathlib import Path

import httpx
import pytest
import trustme
import websockets
from typer.testing import CliRunner

from gazetable.cli.main import app
from gazetable.cli.web_cmd import start_web
from gazetable.core.rig import default_rig
from gazetable.service.config import WebConfig
from gazetable.service.store import open_store


@pytest.fixture(scope="module")
def ca():
    return trustme.CA()


@pytest.fixture(scope="module")
def cert_files(ca, tmp_path_factory):
    d = tmp_path_factory.mktemp("tls")
    cert = ca.issue_cert("127.0.0.1", "localhost")
    cert.cert_chain_pems[0].write_to_path(str(d / "cert.pem"))
    for pem in cert.cert_chain_pems[1:]:
        pem.write_to_path(str(d / "cert.pem"), append=True)
    cert.private_key_pem.write_to_path(str(d / "key.pem"))
    return d / "cert.pem", d / "key.pem"


def test_https_with_secure_cookies(ca, cert_files, tmp_path):
    cert, key = cert_files
    store = open_store(tmp_path / "data")
    web = WebConfig(tls_cert=cert, tls_key=key)
    cfg = types.SimpleNamespace(data_dir=tmp_path / "data", web=web)
    lines: list[str] = []
    url, stop = start_web(cfg, store, lambda: {}, default_rig(), port=0, announce=lines.append)
    try:
        assert url.startswith("https://127.0.0.1:")
        password = re.search(r"one-time password (\S+)", lines[0]).group(1)
        verify = ssl.create_default_context()
        ca.configure_trust(verify)
        with httpx.Client(base_url=url, verify=verify, timeout=10.0) as c:
            r = c.post("/login", json={"username": "therapist", "password": password})
            assert r.status_code == 200, r.text
            cookies = r.headers.get_list("set-cookie")
            assert len(cookies) == 2 and all("; Secure" in h and "SameSite=strict" in h for h in cookies), cookies
            assert c.get("/me").json()["user"] == "therapist"
        with httpx.Client(base_url=url, timeout=10.0) as untrusting, pytest.raises(httpx.ConnectError):
            untrusting.get("/health")  # the default trust store does not know the test CA
        with httpx.Client(timeout=5.0) as plain, pytest.raises(httpx.HTTPError):
            plain.get(url.replace("https://", "http://") + "health")  # no clear-text answer on that port
    finally:
        stop()
        store.close()


def _check(tmp_path, web_toml: str) -> tuple[int, str]:
    cfg = tmp_path / "c.toml"
    cfg.write_text(f'data_dir = "{tmp_path / "d"}"\n[web]\n{web_toml}')
    r = CliRunner().invoke(app, ["config", "check", str(cfg)])
    return r.exit_code, r.output


def test_config_check_refuses_clear_text_off_loopback(tmp_path, cert_files):
    cert, key = cert_files
    code, out = _check(tmp_path, 'host = "0.0.0.0"\n')
    assert code == 1 and "web: host '0.0.0.0' is not loopback" in out and "(line 2)" in out, out
    code, out = _check(tmp_path, 'host = "0.0.0.0"\nbehind_proxy = true\ntrusted_proxies = ["10.0.0.2"]\n')
    assert code == 0, out
    code, out = _check(tmp_path, f'host = "0.0.0.0"\ntls_cert = "{cert}"\ntls_key = "{key}"\n')
    assert code == 0, out
    code, out = _check(tmp_path, f'tls_cert = "{cert}"\n')
    assert code == 1 and "tls_cert and tls_key go together" in out, out
    code, out = _check(tmp_path, f'tls_cert = "{cert}"\ntls_key = "{cert}"\n')  # a certificate is no key
    assert code == 1 and "web.tls_cert/tls_key: cannot load" in out and "(line 3)" in out, out
    code, out = _check(tmp_path, 'behind_proxy = true\ntrusted_proxies = ["nginx"]\n')
    assert code == 1 and "'nginx' is not an IP address" in out, out
    code, out = _check(tmp_path, 'host = "::1"\n')
    assert code == 0, out


@pytest.mark.parametrize("trusted,slowed", [(["127.0.0.1"], False), (["10.0.0.2"], True)])
def test_forwarded_for_counts_only_from_the_trusted_proxy(tmp_path, trusted, slowed):
    store = open_store(tmp_path / "data")
    cfg = types.SimpleNamespace(data_dir=tmp_path / "data",
                                web=WebConfig(behind_proxy=True, trusted_proxies=trusted))
    lines: list[str] = []
    url, stop = start_web(cfg, store, lambda: {}, default_rig(), port=0, announce=lines.append)
    try:
        with httpx.Client(base_url=url, timeout=10.0) as c:
            codes = [c.post("/login", json={"username": f"guess{i}", "password": "wrong password!"},
                            headers={"X-Forwarded-For": f"192.0.2.{i}"}).status_code for i in range(11)]
            # 10 failures from one address are free, the 11th waits: distinct forwarded addresses
            # are distinct clients only when the proxy they came through is trusted.
            assert codes == [401] * 10 + [429 if slowed else 401], codes
            if not slowed:  # behind the proxy the cookies are Secure (it serves HTTPS)
                password = re.search(r"one-time password (\S+)", lines[0]).group(1)
                r = c.post("/login", json={"username": "therapist", "password": password},
                           headers={"X-Forwarded-For": "192.0.2.200", "X-Forwarded-Proto": "https"})
                assert r.status_code == 200 and all("; Secure" in h for h in r.headers.get_list("set-cookie"))
    finally:
        stop()
        store.close()


NGINX = shutil.which("nginx")


def _nginx_conf(tmp: Path, *, listen_port: int, app_port: int, cert: Path, key: Path) -> Path:
    """docs/OPERATIONS.md's nginx block as written, with this test's ports and certificate."""
    doc = (Path(__file__).resolve().parents[2] / "docs" / "OPERATIONS.md").read_text()
    block = doc.split("```nginx\n", 1)[1].split("```", 1)[0]
    for old, new in (("listen 443 ssl;", f"listen 127.0.0.1:{listen_port} ssl;"),
                     ("/etc/ssl/gazetable/cert.pem", str(cert)), ("/etc/ssl/gazetable/key.pem", str(key)),
                     ("proxy_pass http://127.0.0.1:8080;", f"proxy_pass http://127.0.0.1:{app_port};")):
        assert old in block, f"docs/OPERATIONS.md's nginx block no longer has {old!r}"
        block = block.replace(old, new)
    conf = tmp / "nginx.conf"
    conf.write_text(f"daemon off; master_process off; pid {tmp}/nginx.pid; error_log {tmp}/error.log warn;\n"
                    "events { worker_connections 64; }\n"
                    f"http {{ access_log off; client_body_temp_path {tmp}/body; proxy_temp_path {tmp}/proxy;\n"
                    f"{block}}}\n")
    return conf


@pytest.mark.skipif(NGINX is None, reason="nginx is not installed (apt-get install nginx-light)")
def test_the_documented_nginx_block_fronts_the_service(ca, cert_files, tmp_path, caplog):
    from gazetable.web.dashboard import Dashboard
    from tests.netprobe import VISER_SUBPROTOCOL
    from tests.procs import free_port, running

    cert, key = cert_files
    store = open_store(tmp_path / "data")
    cfg = types.SimpleNamespace(data_dir=tmp_path / "data", web=WebConfig(behind_proxy=True))
    lines: list[str] = []
    dash = Dashboard(default_rig(), port=free_port())
    url, stop = start_web(cfg, store, dash, default_rig(), port=0, announce=lines.append)
    password = re.search(r"one-time password (\S+)", lines[0]).group(1)
    port = free_port()
    conf = _nginx_conf(tmp_path, listen_port=port, app_port=int(url.rsplit(":", 1)[1].strip("/")), cert=cert, key=key)
    verify = ssl.create_default_context()
    ca.configure_trust(verify)
    front = f"https://127.0.0.1:{port}"
    try:
        with running([NGINX, "-p", str(tmp_path), "-c", str(conf), "-e", str(tmp_path / "error.log")],
                     stderr=subprocess.PIPE, text=True) as nginx:
            transport = httpx.HTTPTransport(verify=verify, local_address="127.0.0.2")  # a client elsewhere
            with httpx.Client(base_url=front, transport=transport, timeout=10.0) as c:
                for _ in range(100):
                    try:
                        c.get("/health")
                        break
                    except httpx.ConnectError:
                        assert nginx.poll() is None, nginx.stderr.read()
                        time.sleep(0.05)
                with caplog.at_level(logging.INFO, logger="gazetable.web.limits"):
                    r = c.post("/login", json={"username": "nobody", "password": "wrong password!"},
                               headers={"X-Forwarded-For": "6.6.6.6"})
                assert r.status_code == 401
                assert "failed login for 'nobody' from 127.0.0.2" in caplog.text  # nginx's $remote_addr, not the forgery
                r = c.post("/login", json={"username": "therapist", "password": password})
                assert r.status_code == 200 and all("; Secure" in h for h in r.headers.get_list("set-cookie"))
                cookie = c.cookies["gt_session"]

            async def dashboard(origin: str) -> int:
                async with websockets.connect(front.replace("https", "wss") + "/dashboard", ssl=verify, origin=origin,
                                              subprotocols=[VISER_SUBPROTOCOL], max_size=None,
                                              additional_headers={"Cookie": f"gt_session={cookie}"}) as ws:
                    return len(await asyncio.wait_for(ws.recv(), 10.0))

            assert asyncio.run(dashboard(front)) > 0  # the WebSocket upgrade and the Origin check pass nginx
            with pytest.raises(websockets.exceptions.InvalidStatus):
                asyncio.run(dashboard("https://evil.example"))
    finally:
        stop()
        store.close()
