"""A label that comes after its segments left the learner's pool (a slow annotator) is counted and
still trained on, from the segments the labeller's stored query carries. Real learner, actor and
human-mode labeller processes over Zenoh; the annotators speak HTTP."""

from __future__ import annotations

import httpx
import pytest

from services.launcher import Launcher
from tests.human_helpers import free_port
from tests.svc_helpers import status, stored_labels, wait_for, write_config

pytestmark = pytest.mark.slow
A = {"Authorization": "Bearer tok-alice"}
B = {"Authorization": "Bearer tok-bob"}


def test_a_label_for_evicted_segments_is_counted_and_used(tmp_path):
    port = free_port()
    url = f"http://127.0.0.1:{port}"
    # The pool keeps two episodes (10 segments): a query's segments are gone three episodes later.
    conf = write_config(tmp_path / "c.toml", steps=100_000, label_timeout=10, slack=20,
                        pool_episodes=2)
    env = {"MUJOCO_GL": "egl", "TREND_LABELLER__MODE": "human", "TREND_LABELLER__HUMAN__PORT": str(port),
           "TREND_LABELLER__HUMAN__TOKENS": '{alice = "tok-alice", bob = "tok-bob"}',
           "TREND_LABELLER__HUMAN__LEASE_S": "600",
           # human mode's rounds are asynchronous: the reward is trained on bob's 19 labels once the
           # oldest is 5 s old, while alice's query stays open
           "TREND_LEARNER__RETRAIN_AFTER_S": "5"}
    la = Launcher(str(conf), tmp_path / "run", actors=1, steps=None, extra_env=env)
    la.start_learner()
    la.start_labeller()
    la.start_actor(0)
    try:
        def health():
            try:
                return httpx.get(url + "/api/health", timeout=2).json()
            except httpx.HTTPError:
                return {}

        wait_for(lambda: health().get("queries_pending", 0) >= 20, 120, "the first round's queries")
        held = httpx.get(url + "/api/next", headers=A).json()  # alice watches this one for a long time
        for _ in range(19):  # bob answers the rest of the round at once
            q = httpx.get(url + "/api/next", headers=B).json()
            r = httpx.post(url + f"/api/queries/{q['query_id']}/label", headers=B,
                           json={"choice": "left", "lease_id": q["lease_id"]})
            assert r.status_code == 200
        wait_for(lambda: status(la.run_dir).get("reward_rounds", 0) >= 1, 60, "the round without alice's label")
        steps = status(la.run_dir)["env_steps"]
        wait_for(lambda: status(la.run_dir)["env_steps"] >= steps + 350, 180, "three more episodes")
        before = status(la.run_dir)
        assert before["labels"] == 19
        r = httpx.post(url + f"/api/queries/{held['query_id']}/label", headers=A,
                       json={"choice": "right", "lease_id": held["lease_id"]})
        assert r.status_code == 200
        wait_for(lambda: status(la.run_dir).get("labels_evicted", 0) > before.get("labels_evicted", 0), 30,
                 "the learner to see alice's late label")
        after = status(la.run_dir)
        assert after["labels_evicted"] == before["labels_evicted"] + 1
        assert after["labels_evicted_used"] == before["labels_evicted_used"] + 1
        # no label lost: the learner trains on every label the labeller stored
        wait_for(lambda: status(la.run_dir)["labels"] == stored_labels(la.run_dir) == 20, 30, "all 20 labels")
    finally:
        la.stop()
