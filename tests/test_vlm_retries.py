"""A VLM labeller pays for a bounded number of attempts per query, then gives the query up for good
(counted, and offered to annotators when a human fallback is on); every failed attempt is in the
audit log with its reason and HTTP status. A labeller process, real Zenoh, a fake Gemini at the wire."""

from __future__ import annotations

import json
import sqlite3
import time

import httpx
import pytest

from services.bus import trend_pb2 as pb
from tests.fake_gemini import FakeGemini
from tests.human_helpers import FakeLearner, LabellerProcess, free_port, segments
from tests.svc_helpers import wait_for

pytestmark = pytest.mark.slow
ATTEMPTS = 3


def _env(base_url: str, **extra: str) -> dict[str, str]:
    return {"TREND_LABELLER__MODE": "vlm", "TREND_LABELLER__VLM__MODEL": "fake-model",
            "TREND_LABELLER__VLM__BASE_URL": json.dumps(base_url), "GEMINI_API_KEY": "k-1",
            "TREND_LABELLER__VLM__RENDER_SIZE": "96", "TREND_LABELLER__VLM__IMAGE_SIZE": "64",
            "TREND_LABELLER__VLM__MAX_RETRIES": "0", "TREND_LABELLER__VLM__RETRY_FAILED_AFTER_S": "0.3",
            "TREND_LABELLER__VLM__MAX_ATTEMPTS_PER_QUERY": str(ATTEMPTS), **extra}


def _audit(tmp_path) -> list[tuple]:
    with sqlite3.connect(tmp_path / "labeller" / "vlm.sqlite3") as c:
        return c.execute("SELECT stage, outcome, error, status, message FROM vlm_requests WHERE query_id=400 "
                         "ORDER BY id").fetchall()


@pytest.mark.parametrize("failure", ["unparsable", "http_503", "url_without_scheme"])
def test_a_query_that_keeps_failing_is_tried_a_bounded_number_of_times_and_each_failure_is_logged(
        tmp_path, failure):
    fake = FakeGemini(answer="Picture 2, probably." if failure == "unparsable" else "1")
    base = fake.start(free_port())
    if failure == "http_503":
        fake.plan.extend([("status", 503)] * 20)
    if failure == "url_without_scheme":
        base = base.removeprefix("http://")  # a config mistake: the SDK cannot send anything
    port = free_port()
    lab = LabellerProcess(tmp_path, _env(base, TREND_LABELLER__VLM__HUMAN_FALLBACK="true",
                                         TREND_LABELLER__HUMAN__PORT=str(port),
                                         TREND_LABELLER__HUMAN__TOKENS='{alice = "tok-alice"}'))
    lab.start()
    learner = FakeLearner(lab.endpoint)
    try:
        learner.wait_connected()
        s = segments(2, seed=3)
        learner.ask(400, s[0], s[1])
        wait_for(lambda: lab.status().get("queries_exhausted") == 1, 60, "the query to be given up")
        time.sleep(2.0)  # more than six retry periods: no further attempt may follow
        # two-stage: describe, then the answer fails; a URL without its scheme never reaches the server
        per_attempt = {"unparsable": 2, "http_503": 1, "url_without_scheme": 0}[failure]
        assert len(fake.requests) == ATTEMPTS * per_attempt
        st = lab.status()
        assert st["queries_exhausted"] == 1 and st["labels"] == 0 and st["queries_failed"] == 0
        assert st["counters"]["labeller:exhausted"] == 1
        rows = _audit(tmp_path)
        failed = [r for r in rows if r[1] != "ok"]
        assert len(failed) == ATTEMPTS
        for stage, outcome, error, status, message in failed:
            if failure == "unparsable":
                assert (stage, outcome, error, status) == ("answer", "unparsable", "parse", 200)
                assert "Picture 2, probably." in message
            elif failure == "http_503":
                assert (outcome, error, status) == ("error", "server", 503) and "503" in message
            else:
                assert (outcome, error, status) == ("error", "client", None)
                assert "http://" in message and "protocol" in message  # why, in the SDK's own words
        with sqlite3.connect(tmp_path / "labeller" / "labels.sqlite3") as c:
            assert c.execute("SELECT status, attempts FROM queries WHERE id=400").fetchone() == ("exhausted", ATTEMPTS)
            assert c.execute("SELECT COUNT(*) FROM labels").fetchone()[0] == 0
        assert 400 not in learner.labels
        if failure != "unparsable":
            return
        # the human fallback offers the given-up query, and that label reaches the learner
        url = f"http://127.0.0.1:{port}"
        q = httpx.get(url + "/api/next", headers={"Authorization": "Bearer tok-alice"}).json()
        assert q["query_id"] == 400
        r = httpx.post(url + "/api/queries/400/label", headers={"Authorization": "Bearer tok-alice"},
                       json={"choice": "equal", "lease_id": q["lease_id"]})
        assert r.status_code == 200
        wait_for(lambda: 400 in learner.labels, 30, "the annotator's label at the learner")
        assert learner.labels[400].source == "human" and learner.labels[400].choice == pb.PreferenceLabel.EQUAL
    finally:
        learner.close()
        lab.stop()
        fake.stop()
