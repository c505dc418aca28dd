"""The clinic CA (gazetable certs), the router's access control generated from it, and the
config's refusal of plain TCP off the machine and of unusable TLS files."""

from __future__ import annotations

import json
import stat

import pytest
from typer.testing import CliRunner

from gazetable.cli.main import app
from gazetable.service.clinic.acl import access_control, router_config
from gazetable.service.clinic.certs import CertError, ClinicCA, node_cert_problems
from gazetable.service.config import Config, check_config


def _mode(p) -> int:
    return stat.S_IMODE(p.stat().st_mode)


def test_certs_commands_issue_list_renew_with_private_keys(tmp_path):
    d = tmp_path / "certs"
    run = CliRunner()
    assert run.invoke(app, ["certs", "init", "--dir", str(d)]).exit_code == 0
    assert "exists already" in run.invoke(app, ["certs", "init", "--dir", str(d)]).output
    for args in (["room1", "--role", "table"], ["robot1", "--role", "robot", "--table", "room1"],
                 ["screen", "--role", "supervisor"], ["router", "--role", "router", "--host", "10.0.5.2"]):
        r = run.invoke(app, ["certs", "issue", *args, "--dir", str(d)])
        assert r.exit_code == 0, r.output
    bad = run.invoke(app, ["certs", "issue", "robot2", "--role", "robot", "--dir", str(d)])
    assert bad.exit_code == 1 and "a robot needs --table" in bad.output
    assert "exists already" in run.invoke(app, ["certs", "issue", "room1", "--role", "table", "--dir", str(d)]).output
    assert _mode(d) == 0o700 and _mode(d / "ca.key") == 0o600 and _mode(d / "room1.key") == 0o600
    listed = json.loads(run.invoke(app, ["certs", "list", "--dir", str(d), "--json"]).output)
    assert {c["name"]: (c["role"], c["table"]) for c in listed} == {
        "room1": ("table", None), "robot1": ("robot", "room1"), "screen": ("supervisor", None), "router": ("router", None)}
    assert all(360 < c["days_left"] <= 365 for c in listed)
    before = (d / "room1.pem").read_bytes()
    assert run.invoke(app, ["certs", "renew", "room1", "--days", "30", "--dir", str(d)]).exit_code == 0
    assert (d / "room1.pem").read_bytes() != before
    assert "RENEW SOON" in run.invoke(app, ["certs", "list", "--dir", str(d)]).output
    r = run.invoke(app, ["certs", "renew", "--expiring-within", "60", "--dir", str(d)])
    assert "renewed room1" in r.output and "renewed robot1" not in r.output


def test_node_certificate_problems_name_the_file_and_what_to_do(tmp_path):
    ca = ClinicCA(tmp_path / "c")
    ca.init()
    ca.issue("room1", role="table")
    ca.issue("old", role="table", days=-1)
    other = ClinicCA(tmp_path / "other")
    other.init()
    other.issue("room1", role="table")
    ok = dict(ca=ca.ca_cert_path, cert=ca.cert_path("room1"), key=ca.key_path("room1"))
    assert node_cert_problems(**ok, common_name="room1") == []
    (wrong_name,) = node_cert_problems(**ok, common_name="room2")
    assert "common name is 'room1', not this table's id 'room2'" in wrong_name
    (expired,) = node_cert_problems(ca=ca.ca_cert_path, cert=ca.cert_path("old"), key=ca.key_path("old"))
    assert "expired on" in expired and "renew" in expired
    foreign = node_cert_problems(ca=ca.ca_cert_path, cert=other.cert_path("room1"), key=other.key_path("room1"))
    assert foreign == [f"{other.cert_path('room1')}: not signed by the clinic CA {ca.ca_cert_path}"]
    (mismatch,) = node_cert_problems(ca=ca.ca_cert_path, cert=ca.cert_path("room1"), key=ca.key_path("old"))
    assert "not the key of" in mismatch


def test_access_control_gives_each_role_only_its_keys(tmp_path):
    ca = ClinicCA(tmp_path)
    ca.init()
    ca.issue("room2", role="table")
    ca.issue("arm", role="robot", table="room2")
    ca.issue("screen", role="supervisor")
    ca.issue("router", role="router", hosts=("127.0.0.1",))
    acl = access_control(ca.list())
    rules = {r["id"]: r for r in acl["rules"]}
    assert acl["default_permission"] == "deny" and {s["id"] for s in acl["subjects"]} == {
        "cn_room2", "cn_arm", "cn_screen"}
    assert rules["cn_room2_send"]["key_exprs"] == ["gazetable/room2/**"]
    assert rules["cn_room2_hear"]["key_exprs"] == ["gazetable/room2/**"] and "put" in rules["cn_room2_hear"]["messages"]
    assert "put" not in rules["cn_room2_asked"]["messages"]  # others' interests across tables, not their data
    assert rules["cn_arm_inputs"] == {"id": "cn_arm_inputs", "messages": ["put"], "flows": ["ingress"],
                                      "permission": "allow",
                                      "key_exprs": ["gazetable/room2/cue", "gazetable/room2/marker",
                                                    "gazetable/room2/pose"]}
    assert "put" not in rules["cn_screen_ask"]["messages"] and rules["cn_screen_ask"]["key_exprs"] == ["gazetable/**"]
    conf = router_config(ca, router_name="router", listen=["tls/0.0.0.0:7447"])
    assert conf["transport"]["link"]["protocols"] == ["tls"] and conf["transport"]["link"]["tls"]["enable_mtls"]
    with pytest.raises(CertError, match="TLS only"):
        router_config(ca, router_name="router", listen=["tcp/0.0.0.0:7447"])
    with pytest.raises(CertError, match="--role router"):
        router_config(ca, router_name="room2", listen=["tls/0.0.0.0:7447"])


def test_config_refuses_plain_tcp_off_the_machine_with_the_upgrade_steps(tmp_path):
    with pytest.raises(ValueError, match="plain TCP") as exc:
        Config.model_validate({"zenoh": {"mode": "client", "connect": ["tcp/10.0.5.2:7447"], "listen": []}})
    assert "gazetable certs issue" in str(exc.value) and "allow_plaintext = true" in str(exc.value)
    Config.model_validate({"zenoh": {"connect": ["tcp/10.0.5.2:7447"], "allow_plaintext": True}})
    Config.model_validate({"zenoh": {"listen": ["tcp/127.0.0.1:7447", "tcp/[::1]:7448"], "connect": ["tcp/localhost:1"]}})
    with pytest.raises(ValueError, match=r"needs \[zenoh.tls\]"):
        Config.model_validate({"zenoh": {"connect": ["tls/10.0.5.2:7447"]}})
    ca = ClinicCA(tmp_path / "certs")
    ca.init()
    ca.issue("room9", role="table")
    cfg = tmp_path / "c.toml"
    cfg.write_text('table_id = "room1"\n[zenoh]\nconnect = ["tls/10.0.5.2:7447"]\n[zenoh.tls]\nca = "certs/ca.pem"\n'
                   'cert = "certs/room9.pem"\nkey = "certs/room9.key"\n', encoding="utf-8")
    (err,) = check_config(cfg)
    assert err.startswith("zenoh.tls: ") and "not this table's id 'room1'" in err and "(line 4)" in err


def test_doctor_shows_the_clinic_certificate_and_its_expiry(tmp_path):
    from gazetable.service.doctor.checks import tls_rows

    ca = ClinicCA(tmp_path)
    ca.init()
    ca.issue("room1", role="table")
    ca.issue("room2", role="table", days=10)

    def rows(table: str, cert: str):
        files = {"ca": str(tmp_path / "ca.pem"), "cert": str(tmp_path / f"{cert}.pem"),
                 "key": str(tmp_path / f"{cert}.key")}
        return tls_rows(Config.model_validate({"table_id": table, "zenoh": {"tls": files}}))

    (ok,) = rows("room1", "room1")
    assert ok.status == "pass" and "days left" in ok.detail and "table room1" in ok.detail
    (soon,) = rows("room2", "room2")
    assert soon.status == "warn" and "gazetable certs renew room2" in soon.todo
    (wrong,) = rows("room3", "room1")
    assert wrong.status == "fail" and "not this table's id 'room3'" in wrong.detail
    assert tls_rows(Config.model_validate({})) == []
