"""HTTPS: uvicorn serves ``[web] tls_cert``/``tls_key`` (a trustme test CA), cookies are Secure;
``gazetable config check`` refuses a non-loopback host without TLS unless behind a proxy."""

from __future__ import annotations

import re
import ssl
import types

import httpx
import pytest
import trustme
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
