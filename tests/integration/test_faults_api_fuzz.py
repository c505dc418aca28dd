"""The REST API fuzzed by schemathesis from its own OpenAPI document, logged in: no 5xx.

The server is the product's own wiring (``gazetable.cli.run_cmd.start_web``) in front of a real
daemon replaying a small recorded session into a real store, so session start/stop, markers and
labels reach the daemon's hooks as in the service. The fuzzer sends the session cookie and the
CSRF token, so its requests get past the login and exercise the handlers (as an admin, so the
admin routes too); ``/logout``, ``/me/password`` and an account's password reset or removal are
left out because they could end that login and turn the rest into 401s.
"""

from __future__ import annotations

import json
from pathlib import Path

import pytest
import requests
import schemathesis
from hypothesis import HealthCheck, Phase, given, settings

from gazetable.cli.compose import make_daemon, replay_config
from gazetable.cli.run_cmd import start_web
from gazetable.cli.web_cmd import USERS_DB
from gazetable.core.rig import default_rig
from gazetable.drivers.base import StreamInfo
from gazetable.drivers.fault import write_synthetic_session
from gazetable.service.config import Config, WebConfig
from gazetable.service.store import open_store
from gazetable.web.users import UserDB
from tests.procs import free_port

USER, PASSWORD = "fuzzer", "fuzz-password-123"
EXAMPLES_PER_OPERATION = 60  # 17 operations x 60 examples: well under a minute on this machine
SKIP = {("POST", "/logout"), ("POST", "/me/password"), ("POST", "/users/{name}/password"),
        ("DELETE", "/users/{name}")}


def small_session(path: Path, *, duration_s: float = 2.0) -> Path:
    """The five rig sensors at 160x100, 15 fps: cheap to replay beside the fuzzer."""
    rig = default_rig()
    streams = [StreamInfo(sid, s.role, 160, 100, 15.0, has_depth=s.has_depth) for sid, s in rig.sensors.items()]
    return write_synthetic_session(path, streams=streams, duration_s=duration_s, rig=rig)


@pytest.fixture(scope="module")
def api(tmp_path_factory):
    root = tmp_path_factory.mktemp("fuzz")
    data = root / "data"
    data.mkdir()
    users = UserDB(data / USERS_DB)
    users.add(USER, PASSWORD, role="admin")  # not one-time: no forced password change before the API opens up
    users.close()
    cfg = replay_config(Config(data_dir=data, web=WebConfig(port=free_port())), small_session(root / "s"), loop=True)
    store = open_store(data)
    daemon = make_daemon(cfg, store=store, close_store=False)
    daemon.start()
    handle = start_web(cfg, store=store, daemon=daemon)
    assert handle is not None, "the web part is not installed"
    try:
        yield handle.url.rstrip("/"), daemon
    finally:
        handle.stop()
        daemon.stop()
        store.close()


def test_api_fuzz_logged_in_never_5xx(api):
    url, daemon = api
    http = requests.Session()
    r = http.post(f"{url}/login", json={"username": USER, "password": PASSWORD}, timeout=10)
    assert r.status_code == 200, r.text
    csrf = r.json()["csrf_token"]
    assert http.cookies.get("gt_csrf") == csrf
    spec = http.get(f"{url}/openapi.json", timeout=10).json()
    http.post(f"{url}/children", json={"code": "C1"}, headers={"X-CSRF-Token": csrf}, timeout=10)
    schema = schemathesis.openapi.from_dict(spec)
    server_errors: list[str] = []
    statuses: dict[str, set[int]] = {}
    operations = [res.ok() for res in schema.get_all_operations()]
    fuzzed = [op for op in operations if (op.method.upper(), op.path) not in SKIP]
    assert len(fuzzed) >= 10, [f"{op.method} {op.path}" for op in operations]
    for op in fuzzed:
        key = f"{op.method.upper()} {op.path}"

        @settings(max_examples=EXAMPLES_PER_OPERATION, deadline=None, database=None, derandomize=True,
                  phases=[Phase.explicit, Phase.generate], suppress_health_check=list(HealthCheck))
        @given(case=op.as_strategy())
        def fuzz(case) -> None:
            resp = case.call(base_url=url, session=http, headers={"X-CSRF-Token": csrf}, timeout=10)
            statuses.setdefault(key, set()).add(resp.status_code)
            if resp.status_code >= 500:
                server_errors.append(f"{key} {case.path_parameters} {case.query} "
                                     f"{json.dumps(case.body, default=str)[:200]} -> {resp.status_code} "
                                     f"{resp.text[:200]}")

        fuzz()
    assert not server_errors, "\n".join(server_errors[:20])
    # The fuzzer got past the login: handlers answered (2xx or validation 4xx), not just 401/403.
    reached = {k for k, codes in statuses.items() if codes - {401, 403}}
    assert len(reached) >= len(fuzzed) - 1, statuses
    assert any(c < 300 for codes in statuses.values() for c in codes)
    # The daemon lived through it.
    assert not daemon.status()["stopping"] and daemon.framesets > 0
    assert http.get(f"{url}/me", timeout=10).status_code == 200
