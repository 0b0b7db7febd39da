"""Least privilege on the bus, end to end: `trend router` started from the committed
docker/zenoh-router-tls.json5 (only the certificate paths and the port changed), certificates made
here (a CA, one per role, one of a foreign CA), and raw Zenoh client sessions holding each role's
certificate. Each role can do its job; what a role may not send never reaches anyone; clients without
a certificate of our CA, or without TLS, get no session at all."""

from __future__ import annotations

import json
import os
import queue
import subprocess
import sys
import time
from pathlib import Path

import pytest
import zenoh

from services.bus import trend_pb2 as pb
from services.bus.acl import CERT_DIR, COMMON_NAMES, TLS_CONFIG, client_tls_config, render_tls_config
from services.bus.codec import decode_segment, parse
from services.bus.keys import Keys
from services.config import BusConfig
from tests.bus_certs import CertAuthority
from tests.human_helpers import ROOT, FakeLearner, LabellerProcess, free_port, terminate
from tests.svc_helpers import wait_for

RUN = "acl"
K = Keys(RUN)
SETTLE_S = 0.5  # after a marker arrived: how long a forwarded forgery would still have to show up


def test_committed_router_config_is_the_one_generated_from_the_keys():
    assert TLS_CONFIG.read_text() == render_tls_config(), (
        "docker/zenoh-router-tls.json5 drifted from services/bus/acl.py: "
        "run `trend router --write-tls-config docker/zenoh-router-tls.json5`")


@pytest.fixture(scope="module")
def bus(tmp_path_factory):
    d = tmp_path_factory.mktemp("acl")
    ca = CertAuthority(d / "certs")
    ca.issue("localhost", "router", server=True)
    paths = {role: ca.issue(cn, role) for role, cn in COMMON_NAMES.items()}
    paths["stranger"] = ca.issue("mallory", "stranger")  # our CA, but a name no rule knows
    foreign = CertAuthority(d / "foreign", name="someone-else")
    paths["foreign"] = foreign.issue(COMMON_NAMES["learner"], "foreign")  # the right name, the wrong CA
    conf = d / "router.json5"
    text = TLS_CONFIG.read_text()
    assert text.count(f'"{CERT_DIR}/') == 3
    conf.write_text(text.replace(f'"{CERT_DIR}/', f'"{ca.out}/'))
    port = free_port()
    env = dict(os.environ, TREND_BUS__ZENOH_CONFIG=json.dumps(str(conf)))
    log = open(d / "router.log", "wb")  # noqa: SIM115 (kept open for the child)
    router = subprocess.Popen([sys.executable, "-m", "services.cli", "router", "--listen", f"tls/127.0.0.1:{port}"],
                              env=env, cwd=ROOT, stdout=log, stderr=subprocess.STDOUT)
    b = Bus(port, ca.ca_pem, paths)
    b.router_config = conf
    try:
        wait_for(lambda: b.try_open("learner"), 30, "the TLS router")
        yield b
    finally:
        b.close()
        terminate(router)
        log.close()


class Bus:
    """Client sessions to the router, one per certificate."""

    def __init__(self, port: int, ca: Path, paths: dict[str, tuple[Path, Path]]):
        self.port, self.ca, self.paths = port, ca, paths
        self.sessions: dict[str, zenoh.Session] = {}
        self.opened: list[zenoh.Session] = []  # every session opened, to close
        self.router_config: Path | None = None  # the committed file with this test's certificate paths

    def config(self, who: str | None, scheme: str = "tls", ca: Path | None = None) -> zenoh.Config:
        c = zenoh.Config()
        c.insert_json5("mode", '"client"')
        c.insert_json5("scouting/multicast/enabled", "false")
        c.insert_json5("connect/endpoints", json.dumps([f"{scheme}/localhost:{self.port}"]))
        c.insert_json5("transport/link/tls/root_ca_certificate", json.dumps(str(ca or self.ca)))
        if who is not None:
            cert, key = self.paths[who]
            c.insert_json5("transport/link/tls/connect_certificate", json.dumps(str(cert)))
            c.insert_json5("transport/link/tls/connect_private_key", json.dumps(str(key)))
            c.insert_json5("transport/link/tls/enable_mtls", "true")  # without it no certificate is sent
        return c

    def try_open(self, who: str) -> zenoh.Session | None:
        try:
            s = zenoh.open(self.config(who))
        except zenoh.ZError:
            return None
        self.sessions.setdefault(who, s)
        self.opened.append(s)
        return s

    def open_another(self, who: str) -> zenoh.Session:
        """A second session with the same certificate."""
        s = self.try_open(who)
        assert s is not None
        return s

    def __getitem__(self, who: str) -> zenoh.Session:
        return self.sessions.get(who) or wait_for(lambda: self.try_open(who), 10, f"a session for {who}")

    def close(self) -> None:
        for s in self.opened:
            s.close()


class Collector:
    """A subscriber that only queues (key, payload): Zenoh's thread must not block."""

    def __init__(self, session: zenoh.Session, key: str):
        self.q: queue.Queue[tuple[str, bytes]] = queue.Queue()
        self.sub = session.declare_subscriber(key, lambda s: self.q.put((str(s.key_expr), s.payload.to_bytes())))

    def got(self) -> list[tuple[str, bytes]]:
        out = []
        while not self.q.empty():
            out.append(self.q.get_nowait())
        return out

    def until(self, want: tuple[str, bytes], timeout: float = 10) -> list[tuple[str, bytes]]:
        """Everything received up to and including ``want``; AssertionError if it does not come."""
        seen: list[tuple[str, bytes]] = []
        deadline = time.time() + timeout
        while time.time() < deadline:
            try:
                seen.append(self.q.get(timeout=0.1))
            except queue.Empty:
                continue
            if seen[-1] == want:
                return seen
        raise AssertionError(f"{want} never arrived; got {seen}")

    def close(self) -> None:
        self.sub.undeclare()


def _matched(pub: zenoh.Publisher) -> bool:
    return pub.matching_status.matching


def _replies(session: zenoh.Session, selector: str) -> list[bytes]:
    return [r.ok.payload.to_bytes() for r in session.get(selector, timeout=2.0) if r.ok is not None]


def test_each_role_can_do_its_job(bus):
    learner, labeller, actor = bus["learner"], bus["labeller"], bus["actor"]
    at_learner = {k: Collector(learner, k) for k in (K.segments, K.evals, K.label_stream)}
    at_actor = {k: Collector(actor, k) for k in (K.policy, K.control)}
    at_labeller = Collector(labeller, K.queries)
    alive: queue.Queue[str] = queue.Queue()  # "PUT key" when a token appears, "DELETE key" when it goes
    alive_sub = learner.liveliness().declare_subscriber(
        K.alive_all, lambda s: alive.put(f"{str(s.kind).split('.')[-1]} {s.key_expr}"), history=True)
    policy_q = learner.declare_queryable(K.policy, lambda q: q.reply(K.policy, b"weights-v7"))
    labels_q = labeller.declare_queryable(K.labels, lambda q: q.reply(K.labels, b"label-record"))
    tokens = [actor.liveliness().declare_token(K.alive("explore", "a0")),
              labeller.liveliness().declare_token(K.alive("labeller", "labeller")),
              learner.liveliness().declare_token(K.alive("learner", "learner"))]
    try:
        # Publishers see the subscribers across the router (the labeller holds labels until they match).
        pubs = [(actor, K.segment("a0")), (actor, K.eval("a0")), (labeller, K.label(1)), (learner, K.query(1)),
                (learner, K.policy), (learner, K.control)]
        for session, key in pubs:
            pub = session.declare_publisher(key)
            wait_for(lambda pub=pub: _matched(pub), 10, f"a subscriber matching {key}")
            pub.undeclare()

        actor.put(K.segment("a0"), b"seg")
        actor.put(K.eval("a0"), b"eval")
        at_learner[K.segments].until((K.segment("a0"), b"seg"))
        at_learner[K.evals].until((K.eval("a0"), b"eval"))

        learner.put(K.policy, b"weights-v8")
        learner.put(K.control, b"stop")
        at_actor[K.policy].until((K.policy, b"weights-v8"))
        at_actor[K.control].until((K.control, b"stop"))
        assert wait_for(lambda: _replies(actor, K.policy), 10, "the policy reply") == [b"weights-v7"]

        learner.put(K.query(1), b"query")
        at_labeller.until((K.query(1), b"query"))
        labeller.put(K.label(1), b"label")
        at_learner[K.label_stream].until((K.label(1), b"label"))
        assert wait_for(lambda: _replies(learner, f"{K.labels}?since=0"), 10, "the labels reply") == [b"label-record"]

        want = {f"PUT {k}" for k in (K.alive("explore", "a0"), K.alive("labeller", "labeller"),
                                     K.alive("learner", "learner"))}
        seen: set[str] = set()

        def saw(events: set[str]) -> bool:
            seen.update(alive.get_nowait() for _ in range(alive.qsize()))
            return events <= seen

        wait_for(lambda: saw(want), 10, "every role's liveliness token at the learner")
        # `trend health` in each container asks for its own role's token, in a session of its own.
        for who, key in (("actor", K.alive("explore", "a0")), ("labeller", K.alive("labeller", "labeller"))):
            probe = bus.open_another(who)
            got = [str(r.ok.key_expr) for r in probe.liveliness().get(key, timeout=2.0) if r.ok is not None]
            assert got == [key], who
        # An actor leaving is seen too: the learner stops granting it credits.
        tokens.pop(0).undeclare()
        wait_for(lambda: saw({f"DELETE {K.alive('explore', 'a0')}"}), 10, "the actor's token to go")
    finally:
        for t in tokens:
            t.undeclare()
        policy_q.undeclare()
        labels_q.undeclare()
        alive_sub.undeclare()
        for c in (*at_learner.values(), *at_actor.values(), at_labeller):
            c.close()


def test_what_a_role_may_not_send_never_reaches_a_subscriber(bus):
    learner, labeller, actor, stranger = bus["learner"], bus["labeller"], bus["actor"], bus["stranger"]
    # Receivers in sessions of their own: a forger's own subscribers would hear it without the router.
    other_actor, other_labeller = bus.open_another("actor"), bus.open_another("labeller")
    at_learner = {k: Collector(learner, k) for k in (K.segments, K.label_stream, K.evals)}
    at_labeller = Collector(other_labeller, K.queries)
    at_actor = {k: Collector(other_actor, k) for k in (K.policy, K.control)}
    collectors = [*at_learner.values(), at_labeller, *at_actor.values()]
    try:
        # The legitimate sender of each key reaches its subscriber first: the routes are in place.
        routes = [(actor, K.eval("a0"), at_learner[K.evals]), (labeller, K.label(6), at_learner[K.label_stream]),
                  (learner, K.control, at_actor[K.control]), (learner, K.query(6), at_labeller)]
        for sender, key, collector in routes:
            wait_for(lambda s=sender, k=key, c=collector: s.put(k, b"ping") or c.got(), 10, f"a route to {key}")
        time.sleep(SETTLE_S)
        for c in collectors:
            c.got()
        # Forgeries: an actor's label, query, policy and stop; a labeller posing as actor or learner; a
        # certificate of our CA whose name no rule knows.
        actor.put(K.label(5), b"forged")
        actor.put(K.query(5), b"forged")
        actor.put(K.policy, b"forged")
        actor.put(K.control, b"forged")
        labeller.put(K.segment("l0"), b"forged")
        labeller.put(K.policy, b"forged")
        labeller.put(K.control, b"forged")
        labeller.put(K.query(5), b"forged")
        stranger.put(K.segment("s0"), b"forged")
        stranger.put(K.label(5), b"forged")
        # Markers after the forgeries on the same links: once they arrive, the router has judged the rest.
        received = []
        for sender, key, _collector in routes:
            sender.put(key, b"marker")
        for _sender, key, collector in routes:
            received += collector.until((key, b"marker"))
        time.sleep(SETTLE_S)
        received += [m for c in collectors for m in c.got()]
        assert sorted(received) == sorted((key, b"marker") for _, key, _ in routes)

        # Queryables a role may not declare are never asked: no forged policy, no forged labels.
        forged = [actor.declare_queryable(K.labels, lambda q: q.reply(K.labels, b"forged")),
                  labeller.declare_queryable(K.policy, lambda q: q.reply(K.policy, b"forged"))]
        try:
            assert _replies(learner, f"{K.labels}?since=0") == []
            assert _replies(other_actor, K.policy) == []
        finally:
            for q in forged:
                q.undeclare()

        # A liveliness token under another role's key is never seen; the actor's own is.
        alive: queue.Queue[str] = queue.Queue()
        sub = learner.liveliness().declare_subscriber(K.alive_all, lambda s: alive.put(str(s.key_expr)), history=True)
        fake = actor.liveliness().declare_token(K.alive("learner", "impostor"))
        real = actor.liveliness().declare_token(K.alive("explore", "a9"))
        try:
            seen: list[str] = []

            def drain() -> list[str]:
                seen.extend(alive.get_nowait() for _ in range(alive.qsize()))
                return seen

            wait_for(lambda: K.alive("explore", "a9") in drain(), 10, "the actor's own token")
            time.sleep(SETTLE_S)
            assert K.alive("learner", "impostor") not in drain()
        finally:
            fake.undeclare()
            real.undeclare()
            sub.undeclare()
    finally:
        for c in collectors:
            c.close()


@pytest.mark.parametrize("client", ["foreign_ca", "no_certificate", "plain_tcp"])
def test_a_client_without_a_certificate_of_our_ca_gets_no_session(bus, client):
    conf = {"foreign_ca": lambda: bus.config("foreign"),
            "no_certificate": lambda: bus.config(None),
            "plain_tcp": lambda: bus.config(None, scheme="tcp")}[client]()
    t0 = time.time()
    with pytest.raises(zenoh.ZError):
        zenoh.open(conf).close()
    assert time.time() - t0 < 15
    # the router still serves the others
    assert bus["learner"] is not None


@pytest.mark.slow
def test_the_real_actor_and_labeller_serve_a_learner_through_the_router(bus, tmp_path):
    """The services themselves, each with its role's certificate: an actor process's segments and a
    labeller process's labels reach a learner-certificate session, and the learner's stop ends the actor."""
    hk = Keys("h")
    client_conf = {}
    for role in ("actor", "labeller", "learner"):
        cert, key = bus.paths[role]
        client_conf[role] = tmp_path / f"{role}.json5"
        client_conf[role].write_text(json.dumps(client_tls_config(str(bus.ca), str(cert), str(key))))
    endpoint = f"tls/localhost:{bus.port}"

    def bus_env(role: str) -> dict[str, str]:
        return {"TREND_BUS__MODE": "client", "TREND_BUS__CONNECT": json.dumps([endpoint]), "TREND_BUS__LISTEN": "[]",
                "TREND_BUS__ZENOH_CONFIG": json.dumps(str(client_conf[role]))}

    (tmp_path / "lab").mkdir()
    labeller = LabellerProcess(tmp_path / "lab", bus_env("labeller"))
    actor_log = open(tmp_path / "actor.log", "wb")  # noqa: SIM115 (kept open for the child)
    actor_env = dict(os.environ, MUJOCO_GL="egl", TREND_RUN="h", TREND_ACTOR__ID="a0", TREND_ACTOR__POLICY_WAIT_S="1",
                     TREND_ENV__EPISODE_LENGTH="100", TREND_REWARD__SEGMENT_LENGTH="20", **bus_env("actor"))
    learner = FakeLearner(endpoint, BusConfig(mode="client", connect=[endpoint],
                                              zenoh_config=str(client_conf["learner"])))
    segs = Collector(learner.session, hk.segments)
    actor = None
    try:
        labeller.start()
        actor = subprocess.Popen([sys.executable, "-m", "services.cli", "actor", "--run-dir", str(tmp_path / "act")],
                                 env=actor_env, cwd=ROOT, stdout=actor_log, stderr=subprocess.STDOUT)

        def alive() -> set[str]:
            return {str(r.ok.key_expr) for r in learner.session.liveliness().get(hk.alive_all, timeout=1.0)
                    if r.ok is not None}

        wait_for(lambda: {hk.alive("explore", "a0"), hk.alive("labeller", "labeller")} <= alive(), 90,
                 "the actor's and the labeller's tokens")
        grant = pb.Control(run="h", granted_steps={"a0": 10_000}, incarnation=1)
        got: list[bytes] = []

        def two_segments() -> bool:
            learner.session.put(hk.control, grant.SerializeToString())  # until the actor's subscriber is there
            got.extend(p for _, p in segs.got())
            return len(got) >= 2

        wait_for(two_segments, 60, "two segments from the actor process", interval=0.5)
        s0, s1 = (decode_segment(parse(pb.Segment, p), "h") for p in got[:2])
        learner.ask(900, s0, s1)
        wait_for(lambda: 900 in learner.labels, 30, "the labeller process's label")
        assert learner.labels[900].source == "scripted"
        stop = pb.Control(run="h", granted_steps={"a0": 10_000}, incarnation=1, stop=True)
        learner.session.put(hk.control, stop.SerializeToString())
        wait_for(lambda: actor.poll() is not None, 60, "the actor to stop on the learner's word")
        assert actor.returncode == 0
    finally:
        segs.close()
        learner.close()
        terminate(actor)
        labeller.stop()
        actor_log.close()


def test_trend_router_listens_where_the_config_file_says_when_no_endpoint_is_given(bus, tmp_path):
    """With bus.zenoh_config and no --listen, `trend router` keeps the file's TLS endpoint (it used to
    fall back to plain tcp/0.0.0.0:7447)."""
    port = free_port()
    text = bus.router_config.read_text()
    assert '"tls/0.0.0.0:7447"' in text
    conf = tmp_path / "router.json5"
    conf.write_text(text.replace('"tls/0.0.0.0:7447"', f'"tls/127.0.0.1:{port}"'))
    env = dict(os.environ, TREND_BUS__ZENOH_CONFIG=json.dumps(str(conf)))
    router = subprocess.Popen([sys.executable, "-m", "services.cli", "router"], env=env, cwd=ROOT,
                              stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    try:
        assert "listening on the endpoints of" in router.stdout.readline()
        other = Bus(port, bus.ca, bus.paths)
        try:
            assert wait_for(lambda: other.try_open("learner"), 30, "a TLS session on the file's endpoint")
        finally:
            other.close()
    finally:
        terminate(router)
