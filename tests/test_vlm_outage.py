"""A VLM endpoint that is down for a long stretch (time compressed by config: short breaker cooldown
and retry period): no label is invented, the breaker opens, the outage does not use up the queries'
attempt budget, and once the server is back every query is labelled exactly once. A labeller
process, real Zenoh, a fake Gemini at the wire that is simply not listening during the outage."""

from __future__ import annotations

import json
import sqlite3

import pytest

from services.bus import trend_pb2 as pb
from tests.fake_gemini import FakeGemini
from tests.human_helpers import FakeLearner, LabellerProcess, free_port, segments
from tests.svc_helpers import wait_for

pytestmark = pytest.mark.slow
QUERIES, ATTEMPTS = 4, 3


@pytest.mark.parametrize("retries", [0, 2])  # the outage is not charged to the queries whatever the retries
def test_a_long_outage_invents_no_label_and_every_query_is_labelled_once_the_server_is_back(tmp_path, retries):
    port = free_port()  # nothing listens here until the server "comes back"
    fake = FakeGemini(answer="1")
    lab = LabellerProcess(tmp_path, {
        "TREND_LABELLER__MODE": "vlm", "TREND_LABELLER__VLM__MODEL": "fake-model", "GEMINI_API_KEY": "k-1",
        "TREND_LABELLER__VLM__BASE_URL": json.dumps(f"http://127.0.0.1:{port}"),
        "TREND_LABELLER__VLM__RENDER_SIZE": "96", "TREND_LABELLER__VLM__IMAGE_SIZE": "64",
        "TREND_LABELLER__VLM__MAX_RETRIES": str(retries), "TREND_LABELLER__VLM__BREAKER_FAILURES": "2",
        "TREND_LABELLER__VLM__BACKOFF_BASE_S": "0.05", "TREND_LABELLER__VLM__BACKOFF_MAX_S": "0.1",
        "TREND_LABELLER__VLM__BREAKER_COOLDOWN_S": "0.4", "TREND_LABELLER__VLM__RETRY_FAILED_AFTER_S": "0.2",
        "TREND_LABELLER__VLM__MAX_ATTEMPTS_PER_QUERY": str(ATTEMPTS), "TREND_LABELLER__VLM__TIMEOUT_S": "5"})
    lab.start()
    learner = FakeLearner(lab.endpoint)
    try:
        learner.wait_connected()
        s = segments(2 * QUERIES, seed=5)
        for i in range(QUERIES):
            learner.ask(500 + i, s[2 * i], s[2 * i + 1])

        def counter(name: str) -> int:
            return lab.status().get("counters", {}).get(name, 0)

        wait_for(lambda: counter("vlm:circuit_open") > 0, 60, "the breaker to open")
        # A long stretch: more failed requests (the breaker's half-open trials) than the whole attempt
        # budget of all queries together, so an outage charged to the queries would have used it up.
        wait_for(lambda: counter("vlm:server") > QUERIES * ATTEMPTS or lab.status().get("queries_exhausted"), 60,
                 "the outage to outlast every budget")
        st = lab.status()
        assert st["labels"] == 0 and not learner.labels
        assert st["queries_exhausted"] == 0, "an outage of the endpoint was charged to the queries"
        assert counter("vlm:requests_ok") == 0 and counter("vlm:trial_failed") > 0

        fake.start(port)  # the server is back
        wait_for(lambda: len(learner.labels) == QUERIES, 60, "every query's label at the learner")
        for qid, label in learner.labels.items():
            assert label.choice == pb.PreferenceLabel.SECOND and label.source == "vlm:fake-model", qid
        st = wait_for(lambda: (st := lab.status()).get("labels") == QUERIES and st, 10, "the status file")
        assert st["queries_exhausted"] == 0 and st["queries_failed"] == 0
        with sqlite3.connect(tmp_path / "labeller" / "labels.sqlite3") as c:
            per_query = dict(c.execute("SELECT query_id, COUNT(*) FROM labels GROUP BY query_id").fetchall())
        assert per_query == {500 + i: 1 for i in range(QUERIES)}
        assert len(fake.requests) == 2 * QUERIES  # two-stage, one answer each: no query was asked twice
    finally:
        learner.close()
        lab.stop()
        fake.stop()
