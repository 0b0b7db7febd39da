"""The learner service's pure parts, in-process: the credit limiter, the round waiter, the eval
aggregator."""

from __future__ import annotations

from services.config import load_service_config
from services.learner.credits import CreditLimiter
from services.learner.evals import EvalAggregator
from services.learner.rounds import RoundWaiter, trains_in_background
from services.learner.service import round_mode


def test_credits_stop_actors_where_the_first_round_is_due_then_follow_the_updates():
    lim = CreditLimiter(seed_steps=100, updates_per_step=1.0, slack=20, total_steps=1000, segment_length=20)
    assert lim.allowed(0, 0, learning=False) == 100  # no round asked yet: no step past the seed steps
    assert lim.allowed(100, 0, learning=False, start=100) == 120  # asked: the slack, while its labels come
    assert lim.allowed(120, 30, learning=True, start=100) == 150  # 30 updates pay for 30 steps
    assert lim.allowed(990, 900, learning=True, start=100) == 1000  # never past the run's end
    # The first round was asked late, at 140: steps count from there, or the actors could never
    # earn the updates that release them.
    assert lim.allowed(140, 0, learning=True, start=140) == 160
    assert lim.allowed(100, 0, learning=True) == 120  # the oracle: learning from the seed steps
    half = CreditLimiter(100, 0.5, 0, 1000, 20)
    assert half.allowed(200, 50, learning=True, start=100) == 200  # 50 updates at 0.5 a step: 100 steps


def test_credits_are_shared_in_whole_segments_on_top_of_what_each_actor_sent():
    lim = CreditLimiter(100, 1.0, 20, 1000, 20)
    g = lim.grants({"a": 60, "b": 20}, ["a", "b"], updates=0, learning=False)
    assert g == {"a": 80, "b": 40}  # excess 20 -> ceil(10 / 20) segments each
    assert lim.grants({"a": 60, "b": 60}, ["a", "b"], 0, False, start=100) == {"a": 60, "b": 60}  # held
    assert lim.grants({}, ["a"], 0, False) == {"a": 100}


def test_a_sync_round_blocks_updates_until_answered_or_timed_out():
    w = RoundWaiter("sync", timeout_s=10, retrain_labels=5, retrain_after_s=60)
    assert w.may_open(0.0) and not w.blocks_updates()
    w.open(0.0, asked_at=100, queries=3)
    assert w.blocks_updates() and not w.may_open(1.0)
    w.label(1.0)
    assert not w.should_train(2.0, pending=2)
    assert w.should_train(10.0, pending=2)  # the timeout
    assert w.should_train(2.0, pending=0)  # all answered
    rec = w.trained(2.0, pending=2)
    assert rec == {"asked_at": 100, "labels_new": 1, "wait_s": 2.0}
    assert not w.is_open and not w.blocks_updates()  # closed: the rest is abandoned
    w.open(3.0, 300, 3)
    w.skipped(4.0, retry_s=1.0)
    assert not w.is_open and not w.may_open(4.5) and w.may_open(5.0)


def test_an_async_round_never_blocks_and_retrains_on_enough_labels_old_labels_or_a_full_round():
    w = RoundWaiter("async", timeout_s=10, retrain_labels=3, retrain_after_s=60)
    w.open(0.0, asked_at=100, queries=5)
    assert not w.blocks_updates() and w.may_open(0.0)  # the next round is asked on schedule
    assert not w.should_train(1000.0, pending=5)  # no label, nothing to retrain on, however long
    w.label(1.0)
    w.label(2.0)
    assert not w.should_train(3.0, pending=3)
    assert w.should_train(61.0, pending=3)  # the oldest untrained label is 60 s old
    w.label(4.0)
    assert w.should_train(4.0, pending=2)  # three new labels
    assert w.trained(4.0, pending=2)["labels_new"] == 3
    assert w.is_open  # still waiting for two
    w.label(5.0)
    assert w.should_train(5.0, pending=0)  # the round is complete
    w.trained(5.0, pending=0)
    assert not w.is_open and w.new_labels == 0
    w.label(6.0)  # a late label of an abandoned query counts as new, with no round open
    assert not w.should_train(7.0, pending=0) and w.should_train(66.0, pending=0)


def test_rounds_are_sync_for_the_scripted_labeller_and_async_for_people_and_vlms_unless_set():
    env = {}
    assert round_mode(load_service_config(environ=env)) == "sync"
    assert round_mode(load_service_config(environ={"TREND_LABELLER__MODE": "human"})) == "async"
    assert round_mode(load_service_config(environ={"TREND_LABELLER__MODE": "human",
                                                   "TREND_LEARNER__ROUNDS": "sync"})) == "sync"


def test_evaluations_are_gathered_per_snapshot_even_when_reports_interleave():
    agg = EvalAggregator(episodes=2)
    assert agg.add(500, 10.0, True, 3) is None
    assert agg.add(1000, 50.0, False, 5) is None
    rec = agg.add(500, 20.0, False, 3)
    assert rec == {"env_steps": 500, "success_rate": 0.5, "mean_return": 15.0, "policy_version": 3, "episodes": 2}
    assert agg.add(1000, 70.0, True, 5)["mean_return"] == 60.0
    assert agg.buffer == {}


def test_rounds_train_in_the_background_where_the_setting_and_the_round_mode_say():
    # auto: people and VLMs (async rounds) in the background, the scripted lockstep (sync) inline
    assert trains_in_background("auto", "async", first_round=False)
    assert not trains_in_background("auto", "sync", first_round=False)
    assert trains_in_background("background", "sync", first_round=False)
    assert not trains_in_background("inline", "async", first_round=False)
    # the first round never: nothing can update before it
    assert not any(trains_in_background(s, m, first_round=True)
                   for s in ("auto", "background", "inline") for m in ("sync", "async"))
