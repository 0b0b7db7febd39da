"""The human labelling API over real HTTP (uvicorn in the labeller process), SQLite durability,
labels reaching a learner over Zenoh, and a fuzz pass over the OpenAPI schema."""

from __future__ import annotations

import sqlite3
import time

import httpx
import pytest

from tests.human_helpers import FakeLearner, HumanLabeller, segments
from tests.svc_helpers import wait_for

pytestmark = pytest.mark.slow
A = {"Authorization": "Bearer tok-alice"}
B = {"Authorization": "Bearer tok-bob"}


@pytest.fixture
def world(tmp_path, request):
    # 2 s leases for the expiry test; a test may ask for longer ones (indirect parametrisation)
    lab = HumanLabeller(tmp_path, overlap=0.0, lease_s=getattr(request, "param", 2.0))
    lab.start()
    learner = FakeLearner(lab.endpoint)
    learner.wait_connected()
    segs = segments(6)
    for i in range(3):
        learner.ask(100 + i, segs[2 * i], segs[2 * i + 1])
    wait_for(lambda: httpx.get(lab.url + "/api/health").json()["queries_pending"] == 3, 30, "queries stored")
    yield lab, learner
    learner.close()
    lab.stop()


def test_happy_path_lease_clips_label_stats_and_the_label_reaches_the_learner(world):
    lab, learner = world
    r = httpx.get(lab.url + "/api/next", headers=A)
    assert r.status_code == 200
    q = r.json()
    assert q["query_id"] == 100 and "button" in q["instruction"]
    for side in ("left", "right"):
        clip = httpx.get(lab.url + q[f"{side}_clip"], headers=A, timeout=60)
        assert clip.status_code == 200 and clip.headers["content-type"] == "video/mp4"
        assert clip.content[4:8] == b"ftyp"  # an MP4 container
    # the same annotator asking again keeps the same lease; another annotator gets another query
    assert httpx.get(lab.url + "/api/next", headers=A).json()["query_id"] == 100
    assert httpx.get(lab.url + "/api/next", headers=B).json()["query_id"] == 101
    r = httpx.post(lab.url + "/api/queries/100/label", headers=A, json={"choice": "left"})
    assert r.status_code == 200 and r.json()["choice"] in ("FIRST", "SECOND") and not r.json()["idempotent"]
    # the page's left/right swap is undone: the stored choice matches what "left" showed
    swapped = r.json()["choice"] == "SECOND"
    again = httpx.post(lab.url + "/api/queries/100/label", headers=A, json={"choice": "left"})
    assert again.status_code == 200 and again.json()["idempotent"]
    wait_for(lambda: 100 in learner.labels, 20, "the label over Zenoh")
    m = learner.labels[100]
    assert m.source == "human" and m.annotator == "alice" and m.seq >= 1
    assert m.choice == (2 if swapped else 1)
    stats = httpx.get(lab.url + "/api/stats", headers=B).json()
    assert stats["labelled"] == 1 and stats["pending"] == 2 and stats["per_annotator"]["alice"]["labels"] == 1
    assert stats["you"] == "bob" and 0 <= stats["accuracy"] <= 1
    assert stats["per_annotator"]["alice"]["accuracy"] in (0.0, 1.0)  # one label checked against the truth
    assert httpx.get(lab.url + "/openapi.json").json()["paths"]["/api/next"]
    assert "<video" in httpx.get(lab.url + "/").text


def test_every_error_has_its_status_and_a_reason(world):
    lab, _ = world
    assert httpx.get(lab.url + "/api/next").status_code == 401
    assert httpx.get(lab.url + "/api/next", headers={"Authorization": "Bearer nope"}).status_code == 403
    assert httpx.get(lab.url + "/api/next", headers={"Authorization": "Basic abc"}).status_code == 401
    assert httpx.post(lab.url + "/api/queries/999/label", headers=A, json={"choice": "left"}).status_code == 404
    assert httpx.get(lab.url + "/api/queries/999/clip/left", headers=A).status_code == 404
    r = httpx.post(lab.url + "/api/queries/100/label", headers=A, json={"choice": "maybe"})
    assert r.status_code == 422 and "choice" in r.text
    assert httpx.post(lab.url + "/api/queries/100/label", headers=A, json={"choice": "left", "x": 1}).status_code == 422
    big = httpx.post(lab.url + "/api/queries/100/label", headers={**A, "Content-Type": "application/json"},
                     content=b'{"choice": "left"' + b" " * 10_000 + b"}")
    assert big.status_code == 413 and "bytes" in big.json()["detail"]
    # bob holds 100 -> alice's label for it is a 409; labelled differently afterwards is a 409 too
    assert httpx.get(lab.url + "/api/next", headers=B).json()["query_id"] == 100
    r = httpx.post(lab.url + "/api/queries/100/label", headers=A, json={"choice": "right"})
    assert r.status_code == 409 and "another annotator" in r.json()["detail"]
    assert httpx.post(lab.url + "/api/queries/100/label", headers=B, json={"choice": "equal"}).status_code == 200
    r = httpx.post(lab.url + "/api/queries/100/label", headers=B, json={"choice": "skip"})
    assert r.status_code == 409 and "differently" in r.json()["detail"]


def test_an_expired_lease_goes_to_the_next_annotator(world):
    lab, _ = world
    assert httpx.get(lab.url + "/api/next", headers=A).json()["query_id"] == 100
    assert httpx.get(lab.url + "/api/next", headers=B).json()["query_id"] == 101
    time.sleep(2.5)  # lease_s = 2
    assert httpx.get(lab.url + "/api/next", headers=B).json()["query_id"] == 100
    assert httpx.post(lab.url + "/api/queries/100/label", headers=A, json={"choice": "left"}).status_code == 409


@pytest.mark.parametrize("world", [60.0], indirect=True)  # bob's lease must outlive the restart
def test_kill_9_right_after_a_2xx_loses_nothing_and_the_label_reaches_the_learner(world, tmp_path):
    lab, learner = world
    learner.sub.undeclare()  # the learner is "away": it must get the label after the restart
    q = httpx.get(lab.url + "/api/next", headers=A).json()["query_id"]
    held = httpx.get(lab.url + "/api/next", headers=B).json()["query_id"]
    assert httpx.post(lab.url + f"/api/queries/{q}/label", headers=A, json={"choice": "right"}).status_code == 200
    lab.kill9()
    with sqlite3.connect(tmp_path / "labeller" / "labels.sqlite3") as c:
        assert c.execute("SELECT choice, annotator FROM labels WHERE query_id=?", (q,)).fetchone()[1] == "alice"
    learner.labels.clear()
    learner.sub = learner.session.declare_subscriber(learner.keys.label_stream, learner._on_label)
    lab.start()
    stats = httpx.get(lab.url + "/api/stats", headers=A).json()
    assert stats["labelled"] == 1
    # the lease survived the restart too
    assert httpx.post(lab.url + f"/api/queries/{held}/label", headers=A, json={"choice": "left"}).status_code == 409
    # a label committed but maybe never published before the kill is (re)published after it
    import zenoh

    from services.bus import trend_pb2 as pb

    def stored_ids():
        ids = []
        for r in learner.session.get(f"{learner.keys.labels}?since=0", timeout=3.0,
                                     consolidation=zenoh.ConsolidationMode.NONE):
            if r.ok is not None:
                rec = pb.LabelRecord()
                rec.ParseFromString(r.ok.payload.to_bytes())
                if rec.HasField("label"):
                    ids.append(rec.label.query_id)
        return ids

    assert q in wait_for(stored_ids, 30, "the restarted labeller's labels queryable")


def test_openapi_fuzz_finds_no_server_error(world):
    import schemathesis
    from hypothesis import HealthCheck, settings

    lab, _ = world
    schema = schemathesis.openapi.from_url(lab.url + "/openapi.json")
    failures, calls = [], []
    for op in schema.get_all_operations():
        operation = op.ok()

        @settings(max_examples=25, deadline=None, suppress_health_check=list(HealthCheck))
        def check(case):
            for headers in (A, {}, {"Authorization": "Bearer wrong"}):
                resp = case.call(base_url=lab.url, headers=headers, timeout=60)
                calls.append((case.method, resp.status_code))
                if resp.status_code >= 500:
                    failures.append((case.method, case.formatted_path, resp.status_code, resp.text[:200]))

        operation.as_strategy()  # builds
        from hypothesis import given

        given(operation.as_strategy())(check)()
    assert not failures, failures[:5]
    assert len({m for m, _ in calls}) >= 2 and len(calls) > 100  # every operation was exercised
    assert {c for _, c in calls} & {200, 204} and {c for _, c in calls} & {401, 403, 404, 422}
