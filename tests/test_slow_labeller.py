"""Labellers at human speed: with people labelling (human mode), SAC keeps updating and the actors
keep acting on the current reward while a round's labels trickle in; the reward is retrained as
they come, the next round is asked on schedule, and a label for a query the learner stopped waiting
for is still used. Real learner, actor and human-mode labeller processes over Zenoh; the slow
annotator speaks HTTP."""

from __future__ import annotations

import time

import httpx
import pytest

from services.launcher import Launcher
from tests.human_helpers import free_port
from tests.svc_helpers import metrics, status, stored_labels, wait_for, write_config

pytestmark = pytest.mark.slow
A = {"Authorization": "Bearer tok-alice"}


def _answer(url: str, n: int) -> int:
    """Alice answers up to ``n`` queries now; how many she answered."""
    done = 0
    for _ in range(n):
        r = httpx.get(url + "/api/next", headers=A, timeout=5)
        if r.status_code == 204:
            break
        q = r.json()
        r = httpx.post(url + f"/api/queries/{q['query_id']}/label", headers=A,
                       json={"choice": "left", "lease_id": q["lease_id"]}, timeout=5)
        assert r.status_code == 200
        done += 1
    return done


def test_a_slow_labeller_never_stops_updates_and_every_late_label_is_used(tmp_path):
    port = free_port()
    url = f"http://127.0.0.1:{port}"
    conf = write_config(tmp_path / "c.toml", steps=100_000, label_timeout=1, slack=20)
    env = {"MUJOCO_GL": "egl", "TREND_LABELLER__MODE": "human", "TREND_LABELLER__HUMAN__PORT": str(port),
           "TREND_LABELLER__HUMAN__TOKENS": '{alice = "tok-alice"}', "TREND_LABELLER__HUMAN__LEASE_S": "600",
           "TREND_LEARNER__RETRAIN_LABELS": "5", "TREND_LEARNER__RETRAIN_AFTER_S": "2"}
    la = Launcher(str(conf), tmp_path / "run", actors=1, steps=None, extra_env=env)
    la.start_learner()
    la.start_labeller()
    la.start_actor(0)
    run = la.run_dir
    try:
        health = lambda: httpx.get(url + "/api/health", timeout=2).json()  # noqa: E731
        # Three processes start first (torch, MuJoCo, Zenoh): on a loaded 2-core machine that once took
        # over 120 s (the CI beside a learning run); the test's own waits start after this.
        wait_for(lambda: _ok(health).get("queries_pending", 0) >= 20, 240, "the first round's queries")
        assert _answer(url, 5) == 5  # 5 of 20: enough for a first reward (retrain_labels)
        wait_for(lambda: status(run).get("reward_rounds", 0) >= 1, 60, "the first reward, trained on 5 labels")
        st = status(run)
        assert st["rounds_mode"] == "async" and st["queries_pending"] == 15
        # Nobody labels now, far beyond label_timeout_s (1 s): SAC updates and the actor go on.
        u0, s0 = st["updates"], st["env_steps"]
        time.sleep(8)
        st = status(run)
        assert st["updates"] > u0 + 100 and st["env_steps"] > s0 + 100, (u0, s0, st)
        # The next round is asked on schedule, 200 steps after the first was asked: the first round's
        # 15 open queries are abandoned, not lost.
        wait_for(lambda: status(run).get("queries_abandoned", 0) >= 15, 120, "the second round")
        assert status(run)["queries_late"] >= 15
        # Alice comes back and answers everything, slowly; the learner goes on meanwhile.
        answered = 5
        while True:
            n = _answer(url, 3)
            answered += n
            if n == 0 and _ok(health).get("queries_pending", 0) == 0:
                break
            time.sleep(0.5)
            if answered >= 60:
                break
        wait_for(lambda: status(run).get("labels") == stored_labels(run) == answered, 60, "every label held")
        wait_for(lambda: (metrics(run, "reward") or [{}])[-1].get("labels_total") == answered, 60,
                 "a reward trained on every label, the late ones included")
        rounds = metrics(run, "reward")
        assert all(r["labels_new"] > 0 for r in rounds)
        assert sum(r["labels_new"] for r in rounds) == answered  # each label trained on once it came
        assert rounds[-1]["env_steps"] > rounds[0]["env_steps"]
    finally:
        la.stop()


def _ok(health) -> dict:
    try:
        return health()
    except httpx.HTTPError:
        return {}
