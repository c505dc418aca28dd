"""The clinic router's Zenoh configuration, generated from the certificate registry.

The router listens on TLS only, requires a client certificate signed by the clinic CA (mutual
TLS) and closes a link when the peer's certificate expires. Its access control matches each
link by the certificate's common name: a table may publish, answer and announce only under
``gazetable/<its id>/**`` and hear only its own key space's data (and the interests of those
who subscribe or ask across tables); a robot may publish only its table's
inputs (cue, marker, pose) and hear that table; a supervisor screen may only subscribe and ask
(state, session, liveliness) across tables. Everything else is denied, so a new certificate's
rights come from regenerating this config (``gazetable certs router-config``) and restarting the
router.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

from gazetable.service.clinic.certs import CertInfo, ClinicCA, CertError

# What a link may send into the router (ingress) and receive from it (egress), by Zenoh message.
_SEND_DATA = ["put", "delete", "declare_queryable", "reply", "liveliness_token"]
_ASK = ["declare_subscriber", "query", "liveliness_query", "declare_liveliness_subscriber"]
_ALL = sorted({*_SEND_DATA, *_ASK})
ROBOT_INPUTS = ("cue", "marker", "pose")


def _rule(rule_id: str, messages: list[str], flow: str, keys: list[str]) -> dict[str, Any]:
    return {"id": rule_id, "messages": messages, "flows": [flow], "permission": "allow", "key_exprs": keys}


def access_control(certs: list[CertInfo]) -> dict[str, Any]:
    """Zenoh ``access_control`` for the issued certificates (router certificates get no rights)."""
    rules: list[dict[str, Any]] = []
    subjects: list[dict[str, Any]] = []
    policies: list[dict[str, Any]] = []
    for c in certs:
        if c.role == "router":
            continue
        sid = f"cn_{c.name}"
        subjects.append({"id": sid, "cert_common_names": [c.name]})
        if c.role == "table":
            own = [f"gazetable/{c.name}/**"]
            # A wildcard interest (a supervisor's gazetable/*/attention) reaches a table's declared
            # publishers and queryables only when the table may hear it; the data stays its own.
            mine = [_rule(f"{sid}_send", _ALL, "ingress", own), _rule(f"{sid}_hear", _SEND_DATA, "egress", own),
                    _rule(f"{sid}_asked", _ASK, "egress", ["gazetable/**"])]
        elif c.role == "robot":
            table = [f"gazetable/{c.table}/**"]
            inputs = [f"gazetable/{c.table}/{k}" for k in ROBOT_INPUTS]
            mine = [_rule(f"{sid}_inputs", ["put"], "ingress", inputs),
                    _rule(f"{sid}_ask", _ASK, "ingress", table),
                    _rule(f"{sid}_hear", _SEND_DATA, "egress", table)]
        elif c.role == "supervisor":
            everything = ["gazetable/**"]
            mine = [_rule(f"{sid}_ask", _ASK, "ingress", everything),
                    _rule(f"{sid}_hear", _SEND_DATA, "egress", everything)]
        else:
            raise CertError(f"certificate {c.name}: unknown role {c.role!r} in the registry")
        rules += mine
        policies.append({"id": f"{sid}_policy", "rules": [r["id"] for r in mine], "subjects": [sid]})
    return {"enabled": True, "default_permission": "deny", "rules": rules, "subjects": subjects,
            "policies": policies}


def router_config(ca: ClinicCA, *, router_name: str, listen: list[str]) -> dict[str, Any]:
    """The whole router config (for ``zenohd -c`` or ``gazetable router``) with absolute file paths."""
    info = ca.get(router_name)
    if info.role != "router":
        raise CertError(f"certificate {router_name} is a {info.role} certificate; the router needs one issued "
                        "with --role router (and --host for each address tables connect to)")
    bad = [ep for ep in listen if not ep.startswith("tls/")]
    if bad:
        raise CertError(f"router listen endpoints {bad}: the clinic router listens on TLS only (tls/host:port)")
    folder = Path(ca.folder).resolve()
    return {
        "mode": "router",
        "listen": {"endpoints": list(listen)},
        "connect": {"endpoints": []},
        "scouting": {"multicast": {"enabled": False}, "gossip": {"enabled": True}},
        "transport": {"link": {
            "protocols": ["tls"],
            "tls": {"root_ca_certificate": str(folder / "ca.pem"),
                    "listen_certificate": str(folder / f"{router_name}.pem"),
                    "listen_private_key": str(folder / f"{router_name}.key"),
                    "enable_mtls": True, "close_link_on_expiration": True}}},
        "access_control": access_control(ca.list()),
    }
