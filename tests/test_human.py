"""The human labelling API over real HTTP (uvicorn in the labeller process), SQLite durability,
labels reaching a learner over Zenoh, and a fuzz pass over the OpenAPI schema."""

from __future__ import annotations

import sqlite3
import time

import httpx
import pytest

from services.bus import trend_pb2 as pb
from services.bus.codec import label_to_y
from tests.human_helpers import FakeLearner, HumanLabeller, ReferenceClips, segments, true_returns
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


def _lease(lab, who: dict) -> dict:
    r = httpx.get(lab.url + "/api/next", headers=who)
    assert r.status_code == 200, r.text
    return r.json()


def _label(lab, who: dict, qid: int, choice: str, lease_id: str) -> httpx.Response:
    return httpx.post(lab.url + f"/api/queries/{qid}/label", headers=who, json={"choice": choice, "lease_id": lease_id})


@pytest.mark.parametrize("world", [60.0], indirect=True)  # clips render slowly on a loaded machine
def test_happy_path_lease_clips_label_stats_and_the_label_reaches_the_learner(world, tmp_path):
    lab, learner = world
    ref = ReferenceClips(tmp_path / "ref")
    q = _lease(lab, A)
    assert q["query_id"] == 100 and "button" in q["instruction"] and q["lease_s"] == 60.0
    served = {}
    for side in ("left", "right"):
        clip = httpx.get(lab.url + q[f"{side}_clip"], headers=A, timeout=60)
        assert clip.status_code == 200 and clip.headers["content-type"] == "video/mp4"
        assert clip.content[4:8] == b"ftyp"  # an MP4 container
        served[side] = ref.which(learner.asked[100], clip.content)
    # shuffle seed 3: alice's first pair is shown swapped (sigma_1 on the left), bob's next one is not
    assert served == {"left": 1, "right": 0}
    # the same annotator asking again keeps the same lease; another annotator gets another query
    assert _lease(lab, A)["lease_id"] == q["lease_id"]
    qb = _lease(lab, B)
    assert qb["query_id"] == 101 and qb["lease_id"] != q["lease_id"]
    right_b = httpx.get(lab.url + qb["right_clip"], headers=B, timeout=60).content
    assert ref.which(learner.asked[101], right_b) == 1
    ref.close()
    r = _label(lab, A, 100, "left", q["lease_id"])  # alice prefers what she saw on the left: sigma_1
    assert r.status_code == 200 and r.json()["choice"] == "SECOND" and not r.json()["idempotent"]
    again = _label(lab, A, 100, "left", q["lease_id"])
    assert again.status_code == 200 and again.json()["idempotent"] and again.json()["choice"] == "SECOND"
    assert _label(lab, B, 101, "right", qb["lease_id"]).json()["choice"] == "SECOND"  # right, unswapped: sigma_1
    # what reaches the learner over Zenoh is what each annotator chose, in the learner's terms
    wait_for(lambda: {100, 101} <= set(learner.labels), 20, "the labels over Zenoh")
    for qid, who in ((100, "alice"), (101, "bob")):
        m = learner.labels[qid]
        assert m.source == "human" and m.annotator == who and m.seq >= 1
        assert m.choice == pb.PreferenceLabel.SECOND and label_to_y(m) == 1.0
    stats = httpx.get(lab.url + "/api/stats", headers=B).json()
    assert stats["labelled"] == 2 and stats["pending"] == 1 and stats["per_annotator"]["alice"]["labels"] == 1
    # accuracy against the true returns, computed here from the segments the learner sent
    right = {qid: true_returns(learner.asked[qid])[1] > true_returns(learner.asked[qid])[0] for qid in (100, 101)}
    assert stats["you"] == "bob" and stats["accuracy"] == sum(right.values()) / 2
    assert stats["per_annotator"]["alice"]["accuracy"] == float(right[100])
    assert httpx.get(lab.url + "/openapi.json").json()["paths"]["/api/leases/{lease_id}/renew"]
    assert "<video" in httpx.get(lab.url + "/").text


def test_every_error_has_its_status_and_a_reason(world):
    lab, _ = world
    fake_lease = "0" * 32
    assert httpx.get(lab.url + "/api/next").status_code == 401
    assert httpx.get(lab.url + "/api/next", headers={"Authorization": "Bearer nope"}).status_code == 403
    assert httpx.get(lab.url + "/api/next", headers={"Authorization": "Basic abc"}).status_code == 401
    assert _label(lab, A, 999, "left", fake_lease).status_code == 404
    assert httpx.get(lab.url + "/api/queries/999/clip/left", headers=A).status_code == 404
    r = _label(lab, A, 100, "maybe", fake_lease)
    assert r.status_code == 422 and "choice" in r.text
    r = httpx.post(lab.url + "/api/queries/100/label", headers=A, json={"choice": "left"})
    assert r.status_code == 422 and "lease_id" in r.text  # an answer must name the presentation it answers
    assert _label(lab, A, 100, "left", "not-a-lease").status_code == 422
    assert httpx.post(lab.url + "/api/queries/100/label", headers=A,
                      json={"choice": "left", "lease_id": fake_lease, "x": 1}).status_code == 422
    big = httpx.post(lab.url + "/api/queries/100/label", headers={**A, "Content-Type": "application/json"},
                     content=b'{"choice": "left"' + b" " * 10_000 + b"}")
    assert big.status_code == 413 and "bytes" in big.json()["detail"]
    r = httpx.post(lab.url + f"/api/leases/{fake_lease}/renew", headers=A)
    assert r.status_code == 409 and "no longer yours" in r.json()["detail"]
    assert httpx.post(lab.url + "/api/leases/xyz/renew", headers=A).status_code == 422
    # bob holds 100 -> alice's label for it is a 409, so is her clip request with bob's lease
    qb = _lease(lab, B)
    assert qb["query_id"] == 100
    r = _label(lab, A, 100, "right", qb["lease_id"])
    assert r.status_code == 409 and "another annotator" in r.json()["detail"]
    assert httpx.get(lab.url + qb["left_clip"], headers=A).status_code == 409
    assert httpx.post(lab.url + f"/api/leases/{qb['lease_id']}/renew", headers=A).status_code == 409
    # labelled differently afterwards is a 409 too
    assert _label(lab, B, 100, "equal", qb["lease_id"]).status_code == 200
    r = _label(lab, B, 100, "skip", qb["lease_id"])
    assert r.status_code == 409 and "differently" in r.json()["detail"]


def test_an_expired_lease_goes_to_the_next_annotator(world):
    lab, _ = world
    qa = _lease(lab, A)
    assert qa["query_id"] == 100 and _lease(lab, B)["query_id"] == 101
    time.sleep(2.5)  # lease_s = 2
    qb = _lease(lab, B)
    assert qb["query_id"] == 100 and qb["lease_id"] != qa["lease_id"]
    assert _label(lab, A, 100, "left", qa["lease_id"]).status_code == 409


def test_a_late_answer_after_the_query_was_leased_again_is_refused_never_inverted(world, tmp_path):
    """Alice's lease expires, bob leases the query, bob's lease expires too: alice's late answer must not
    be read with bob's presentation (the old code took the swap from the current lease: inverted, 200)."""
    lab, learner = world
    ref = ReferenceClips(tmp_path / "ref")
    qa = _lease(lab, A)
    alice_left = ref.which(learner.asked[100], httpx.get(lab.url + qa["left_clip"], headers=A, timeout=60).content)
    time.sleep(2.5)
    qb = _lease(lab, B)
    assert qb["query_id"] == 100
    bob_left = ref.which(learner.asked[100], httpx.get(lab.url + qb["left_clip"], headers=B, timeout=60).content)
    ref.close()
    assert alice_left != bob_left  # seed 3: alice saw it swapped, bob did not
    time.sleep(2.5)  # bob's lease has expired as well; nobody holds the query
    r = _label(lab, A, 100, "left", qa["lease_id"])
    assert r.status_code == 409 and "no longer yours" in r.json()["detail"]
    assert httpx.post(lab.url + f"/api/leases/{qa['lease_id']}/renew", headers=A).status_code == 409
    # bob's lease expired but nobody replaced it: his answer is read with his presentation
    assert httpx.post(lab.url + f"/api/leases/{qb['lease_id']}/renew", headers=B).status_code == 200
    r = _label(lab, B, 100, "left", qb["lease_id"])
    assert r.status_code == 200 and r.json()["choice"] == ("FIRST" if bob_left == 0 else "SECOND")
    wait_for(lambda: 100 in learner.labels, 20, "the label over Zenoh")
    assert learner.labels[100].choice == (pb.PreferenceLabel.FIRST if bob_left == 0 else pb.PreferenceLabel.SECOND)
    assert learner.labels[100].annotator == "bob"


def test_renewing_a_lease_keeps_the_query_from_other_annotators(world):
    lab, _ = world
    qa = _lease(lab, A)
    for _ in range(4):  # 4 s in all, twice the 2 s lease
        time.sleep(1.0)
        r = httpx.post(lab.url + f"/api/leases/{qa['lease_id']}/renew", headers=A)
        assert r.status_code == 200 and r.json()["query_id"] == qa["query_id"]
    assert _lease(lab, B)["query_id"] != qa["query_id"]
    assert _label(lab, A, qa["query_id"], "right", qa["lease_id"]).status_code == 200


@pytest.mark.parametrize("world", [60.0], indirect=True)  # bob's lease must outlive the restart
def test_kill_9_right_after_a_2xx_loses_nothing_and_the_label_reaches_the_learner(world, tmp_path):
    lab, learner = world
    qa = _lease(lab, A)
    q = qa["query_id"]
    qb = _lease(lab, B)
    held = qb["query_id"]
    r = _label(lab, A, q, "right", qa["lease_id"])
    assert r.status_code == 200
    lab.kill9()
    with sqlite3.connect(tmp_path / "labeller" / "labels.sqlite3") as c:
        stored = c.execute("SELECT choice, annotator FROM labels WHERE query_id=?", (q,)).fetchone()
    assert stored == (pb.PreferenceLabel.Choice.Value(r.json()["choice"]), "alice")
    lab.start()
    stats = httpx.get(lab.url + "/api/stats", headers=A).json()
    assert stats["labelled"] == 1
    # the lease survived the restart too, with its id
    assert _label(lab, A, held, "left", qb["lease_id"]).status_code == 409
    assert httpx.post(lab.url + f"/api/leases/{qb['lease_id']}/renew", headers=B).status_code == 200
    # The learner's subscription gets the label: published before the kill, or (committed but not yet
    # published when killed) republished by the restarted labeller.
    wait_for(lambda: q in learner.labels, 30, "the label at the learner's subscription")
    assert learner.labels[q].choice == stored[0] and learner.labels[q].annotator == "alice"
    # and a learner that was away asks the labels queryable, which serves it again on request
    import zenoh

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

    assert wait_for(stored_ids, 30, "the restarted labeller's labels queryable") == [q]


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
