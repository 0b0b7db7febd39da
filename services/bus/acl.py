"""Least privilege on the bus: what each role's certificate may do, derived from the wire protocol's
key expressions (keys.py), and the TLS router config that enforces it (docker/zenoh-router-tls.json5).

Zenoh's access control judges every message at the router, per link, from the router's side:
*ingress* is what a client sends (its puts, its subscriber and queryable declarations, its queries,
its replies), *egress* what the router hands it (samples for its subscribers, queries for its
queryables, replies to its queries, other clients' declarations). Both directions are listed, so a
role neither sends nor receives anything outside its own part of DESIGN.md section 4.
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Literal

from services.bus.keys import Keys

Flow = Literal["ingress", "egress"]

# Certificate common names per role (every actor, explore or eval, holds an actor certificate).
COMMON_NAMES: dict[str, str] = {"actor": "trend-actor", "labeller": "trend-labeller", "learner": "trend-learner"}
ACTOR_ROLES = ("explore", "eval")  # the liveliness roles an actor process declares (ActorConfig.role)

TLS_CONFIG = Path(__file__).resolve().parents[2] / "docker" / "zenoh-router-tls.json5"
CERT_DIR = "/certs"


@dataclass(frozen=True)
class Grant:
    flow: Flow
    messages: tuple[str, ...]
    key_exprs: tuple[str, ...]


def grants() -> dict[str, list[Grant]]:
    """Every role's permissions, in the order its rules are written."""
    k = Keys.every_run()
    actor_alive = tuple(k.alive_of(r) for r in ACTOR_ROLES)
    labeller_alive = (k.alive_of("labeller"),)
    learner_alive = (k.alive_of("learner"),)

    def g(flow: Flow, messages: str, *key_exprs: str) -> Grant:
        return Grant(flow, tuple(messages.split()), key_exprs)

    return {
        "actor": [
            g("ingress", "put", k.segments, k.evals),
            g("ingress", "declare_subscriber", k.policy, k.control),
            g("ingress", "query", k.policy),  # a late actor asks for the latest policy
            g("ingress", "liveliness_token liveliness_query", *actor_alive),  # its token; `trend health`
            g("egress", "put", k.policy, k.control),
            g("egress", "reply", k.policy),
            # The learner's subscribers and queryable, so the actor's publisher sees a match.
            g("egress", "declare_subscriber", k.segments, k.evals),
            g("egress", "declare_queryable", k.policy),
            g("egress", "liveliness_token reply", *actor_alive),  # answers to its own liveliness query
        ],
        "labeller": [
            g("ingress", "declare_subscriber", k.queries),
            g("ingress", "put", k.label_stream),
            g("ingress", "declare_queryable reply", k.labels),  # a restarted learner's catch-up
            g("ingress", "liveliness_token liveliness_query", *labeller_alive),
            g("egress", "put", k.queries),
            g("egress", "query", k.labels),
            g("egress", "declare_subscriber", k.label_stream),  # it holds labels until a learner listens
            g("egress", "liveliness_token reply", *labeller_alive),
        ],
        "learner": [
            g("ingress", "declare_subscriber", k.segments, k.label_stream, k.evals),
            g("ingress", "put", k.policy, k.control, k.queries),
            g("ingress", "declare_queryable reply", k.policy),
            g("ingress", "query", k.labels),
            g("ingress", "liveliness_token", *learner_alive),
            g("ingress", "declare_liveliness_subscriber liveliness_query", k.alive_all),  # who is on the bus
            g("egress", "put", k.segments, k.label_stream, k.evals),
            g("egress", "query", k.policy),
            g("egress", "reply", k.labels),
            g("egress", "declare_subscriber", k.policy, k.control, k.queries),
            g("egress", "declare_queryable", k.labels),
            g("egress", "liveliness_token reply", k.alive_all),
        ],
    }


def access_control(common_names: dict[str, str] | None = None) -> dict[str, Any]:
    """The ``access_control`` section of a Zenoh router config: deny by default, one subject per role."""
    names = common_names or COMMON_NAMES
    rules, subjects, policies = [], [], []
    for role, role_grants in grants().items():
        ids = []
        for i, gr in enumerate(role_grants):
            rid = f"{role}-{i}-{gr.flow}"
            ids.append(rid)
            rules.append({"id": rid, "messages": list(gr.messages), "flows": [gr.flow], "permission": "allow",
                          "key_exprs": list(gr.key_exprs)})
        subjects.append({"id": role, "cert_common_names": [names[role]]})
        policies.append({"id": role, "rules": ids, "subjects": [role]})
    return {"enabled": True, "default_permission": "deny", "rules": rules, "subjects": subjects,
            "policies": policies}


def router_tls_config(cert_dir: str = CERT_DIR, listen: str = "tls/0.0.0.0:7447") -> dict[str, Any]:
    """A router for other hosts: mutual TLS (a client without a certificate of our CA cannot connect)
    plus the per-role access control."""
    return {
        "mode": "router",
        "listen": {"endpoints": [listen]},
        "scouting": {"multicast": {"enabled": False}},
        "transport": {"link": {"tls": {
            "root_ca_certificate": f"{cert_dir}/ca.pem",
            "listen_private_key": f"{cert_dir}/router-key.pem",
            "listen_certificate": f"{cert_dir}/router.pem",
            "enable_mtls": True,
        }}},
        "access_control": access_control(),
    }


def client_tls_config(ca: str, certificate: str, private_key: str) -> dict[str, Any]:
    """The TLS part of a host's Zenoh config (``bus.zenoh_config``): its role's certificate, and the CA
    that signed the router's. ``enable_mtls`` is what makes the client present its certificate."""
    return {"transport": {"link": {"tls": {"root_ca_certificate": ca, "connect_certificate": certificate,
                                           "connect_private_key": private_key, "enable_mtls": True}}}}


HEADER = """\
// GENERATED by `trend router --write-tls-config docker/zenoh-router-tls.json5` from services/bus/acl.py
// (the key expressions of services/bus/keys.py); tests/test_bus_acl.py fails when the two drift.
// A router reachable from other hosts: mutual TLS plus least-privilege access control per role.
// Mount ca.pem, router.pem and router-key.pem at /certs (README "Multi-host"); clients connect to
// tls/<host>:7447 with a certificate of the same CA whose common name says its role:
// trend-actor, trend-labeller or trend-learner.
"""


def _dump(value: Any, indent: int = 0) -> str:
    """JSON (valid JSON5) with lists of scalars kept on one line, so each rule reads as one block."""
    pad = "  " * indent
    if isinstance(value, dict):
        items = [f'{pad}  "{k}": {_dump(v, indent + 1)}' for k, v in value.items()]
        return "{\n" + ",\n".join(items) + f"\n{pad}}}"
    if isinstance(value, list) and any(isinstance(v, (dict, list)) for v in value):
        return "[\n" + ",\n".join(f"{pad}  {_dump(v, indent + 1)}" for v in value) + f"\n{pad}]"
    return json.dumps(value)


def render_tls_config() -> str:
    return HEADER + _dump(router_tls_config()) + "\n"


def write_tls_config(path: str | Path = TLS_CONFIG) -> Path:
    path = Path(path)
    path.write_text(render_tls_config())
    return path
