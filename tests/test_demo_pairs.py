"""reward.demo_pairs: each reward round adds (demo window, agent segment) pairs labelled "the demo is
preferred", the demo window starting at the agent segment's episode step; they are free, marked, kept
out of the label counts and the clean ratio, drawn from their own seeded generator (a resumed run
draws the same ones), and they teach r_hat to rank the demonstrated behaviour above the agent's."""

import dataclasses

import numpy as np
import pytest
import torch

from tests.segment_helpers import random_segment
from trend_core.config import ConfigError, RewardConfig, SelectionConfig, load_config
from trend_core.demos import Demos
from trend_core.learner import TrendLearner
from trend_core.reward import RewardEnsemble
from trend_core.reward_training import PreferenceDataset, RewardTrainer

OBS, ACT, H, T = 6, 2, 10, 30  # segments of 10 steps, episodes (and the demo) of 30


def _cfg(demo_pairs: int, reward: dict | None = None, **bc):
    return load_config(environ={}, overrides={
        "reward": {"hidden": 32, "segment_length": H, "epochs": 4, "early_stop_acc": 1.0, "demo_pairs": demo_pairs,
                   **(reward or {})},
        "query": {"per_round": 12, "budget": 120},
        "sac": {"hidden": 16, "batch_size": 8, "seed_steps": 0},
        "demos": {"num_demos": 1}, "bc": bc, "train": {"device": "cpu", "seed": 3}})


def _demos() -> Demos:
    rng = np.random.default_rng(7)
    obs = rng.normal(size=(T + 1, OBS)).astype(np.float32)
    obs[:, 0] += 3.0  # what the demonstrated behaviour looks like: the agent's segments never go there
    return Demos("button-press-v3", [obs], [rng.uniform(-1, 1, (T, ACT)).astype(np.float32)],
                 [np.full(T, 5.0, np.float32)], [True], [0])


def _episode(rng: np.random.Generator, episode: int) -> list:
    return [dataclasses.replace(random_segment(rng, episode, H, OBS, ACT), t0=t0) for t0 in range(0, T, H)]


def _round(lrn: TrendLearner, rng: np.random.Generator, episodes: range) -> dict:
    for e in episodes:
        for seg in _episode(rng, e):
            lrn.add_segment(seg)
    queries = lrn.make_queries()
    lrn.add_labels({q.query_id: float(rng.integers(0, 2)) for q in queries})  # coin flips: no signal
    return lrn.round_record(lrn.train_reward())


def test_a_round_adds_its_demo_pairs_at_the_agent_segments_step_with_the_demo_preferred():
    lrn = TrendLearner(_cfg(demo_pairs=20), OBS, ACT, _demos())
    rec = _round(lrn, np.random.default_rng(0), range(4))
    p = lrn.prefs
    assert (p.labels, p.n_demo, len(p)) == (12, 20, 32)
    assert rec["labels_total"] == 12 and rec["demo_pairs"] == 20 and rec["demo_pairs_total"] == 20
    assert rec["demo_pairs_true"] == 1.0  # the demo's reward (5 a step) beats the agent's (N(0, 1))
    demo = lrn.demos.obs[0]
    pooled = {lrn.pool.get(int(i)).obs[:-1].tobytes(): lrn.pool.get(int(i)).t0 for i in lrn.pool.ids()}
    for i in np.flatnonzero(p.demo[:len(p)]):
        side = int(p.y[i] == 1.0)  # y = 1: the second segment is preferred, so it is the demo's
        t0 = pooled[p.obs[i, 1 - side].tobytes()]  # the other side is a pooled agent segment...
        assert np.array_equal(p.obs[i, side], demo[t0:t0 + H])  # ...and the demo window starts at its step
        assert np.isnan(p.y_true[i])  # kept out of the clean ratio
    assert not p.demo[:12].any() and np.isfinite(p.y_true[:12]).all()  # the labeller's labels come first
    assert set(p.y[:len(p)][p.demo[:len(p)]]) == {0.0, 1.0}  # the demo on either side


def test_demo_pairs_teach_r_hat_to_rank_the_demo_above_the_agent_where_coin_flip_labels_cannot():
    def demo_ranked_above_agent(demo_pairs: int) -> float:
        torch.manual_seed(0)
        lrn = TrendLearner(_cfg(demo_pairs=demo_pairs), OBS, ACT, _demos())
        rng = np.random.default_rng(1)
        for r in range(3):
            _round(lrn, rng, range(4 * r, 4 * r + 4))
        d_obs, d_act = lrn.demos.obs[0], lrn.demos.actions[0]
        r_demo = np.array([lrn.reward_of(d_obs[t:t + H], d_act[t:t + H]).sum() for t in range(0, T, H)])
        held_out = [s for e in range(90, 96) for s in _episode(np.random.default_rng(e), e)]
        r_agent = np.array([lrn.reward_of(s.obs[:-1], s.actions).sum() for s in held_out])
        return float((r_demo[:, None] > r_agent[None, :]).mean())  # pairwise: demo windows vs new agent segments

    assert demo_ranked_above_agent(20) >= 0.95
    assert demo_ranked_above_agent(0) < 0.8


def test_a_tapered_schedule_adds_fewer_pairs_each_round_down_to_its_end_and_keeps_the_stored_ones():
    lrn = TrendLearner(_cfg(demo_pairs=20, reward={"demo_pairs_end": 0, "demo_pairs_decay_steps": 1000}),
                       OBS, ACT, _demos())
    rng = np.random.default_rng(0)
    added = []
    for r, step in enumerate((100, 500, 750, 1000, 4000)):
        lrn.env_steps = step - 3 * T  # the round's three episodes bring it to ``step`` when it opens
        before = lrn.prefs.n_demo
        rec = _round(lrn, rng, range(3 * r, 3 * r + 3))
        added.append(lrn.prefs.n_demo - before)
        assert rec["demo_pairs_total"] == lrn.prefs.n_demo
    assert added == [18, 10, 5, 0, 0]  # 20 * (1 - step / 1000), rounded
    assert lrn.prefs.labels == 5 * 12  # the labeller's queries are not tapered


def test_a_demo_pairs_taper_that_would_grow_stops_the_config_naming_the_key():
    with pytest.raises(ConfigError, match="reward.demo_pairs_end"):
        _cfg(demo_pairs=5, reward={"demo_pairs_end": 6})


def test_a_resumed_learner_draws_the_demo_pairs_the_uninterrupted_one_draws():
    a = TrendLearner(_cfg(demo_pairs=8), OBS, ACT, _demos())
    _round(a, np.random.default_rng(0), range(3))
    b = TrendLearner(_cfg(demo_pairs=8), OBS, ACT, _demos())
    b.load_state_dict(a.state_dict())
    ra, rb = _round(a, np.random.default_rng(1), range(3, 6)), _round(b, np.random.default_rng(1), range(3, 6))
    n = len(a.prefs)
    assert n == len(b.prefs) == 24 + 16 and b.prefs.n_demo == 16
    assert np.array_equal(a.prefs.obs[:n], b.prefs.obs[:n]) and np.array_equal(a.prefs.y[:n], b.prefs.y[:n])
    assert np.array_equal(a.prefs.demo[:n], b.prefs.demo[:n])
    assert ra["demo_pairs_total"] == rb["demo_pairs_total"] == 16


def test_demo_pairs_without_demonstrations_stop_the_config_naming_the_key():
    with pytest.raises(ConfigError, match="reward.demo_pairs"):
        _cfg(demo_pairs=5, enabled=False)
    lrn = TrendLearner(_cfg(demo_pairs=5), OBS, ACT, None)  # built to load a policy: no demos, no rounds
    for seg in _episode(np.random.default_rng(0), 0):
        lrn.add_segment(seg)
    with pytest.raises(ValueError, match="reward.demo_pairs"):  # a round it is asked to train does stop
        lrn.add_demo_pairs(5)


def test_a_checkpoint_of_a_demo_pairs_run_loads_for_evaluation(tmp_path):
    # trend eval (and bench/learn.py's re-evaluation) builds a learner without demos to load the
    # policy: a demo_pairs run's checkpoints must load there, with the checkpoint's own policy.
    from trend_core.evaluation import load_policy
    from trend_core.runfolder import RunFolder

    cfg = load_config(environ={}, overrides={"reward": {"demo_pairs": 5}, "sac": {"hidden": 16},
                                             "train": {"device": "cpu"}})
    lrn = TrendLearner(cfg, 39, 4, None)
    path = tmp_path / "ckpt.pt"
    torch.save({"config": cfg.model_dump(mode="json"), "learner": {"sac": lrn.sac.state_dict()}}, path)
    _cfg2, loaded, _ck = load_policy(path)
    assert loaded.cfg.reward.demo_pairs == 5
    for a, b in zip(loaded.sac.actor.state_dict().values(), lrn.sac.actor.state_dict().values(), strict=True):
        assert torch.equal(a, b)
    assert RunFolder.load_checkpoint(path)["config"]["reward"]["demo_pairs"] == 5


@pytest.mark.parametrize("method", ["tri", "self"])
def test_demo_pairs_are_always_trained_on_and_the_keep_rate_applies_to_the_labellers_pairs_only(method):
    rng = np.random.default_rng(0)
    data = PreferenceDataset(OBS, ACT, H, 128)
    for demo in (False, True):  # 64 of the labeller's pairs, then 64 demo pairs
        obs = rng.normal(size=(64, 2, H, OBS)).astype(np.float32)
        data.add(obs, rng.uniform(-1, 1, (64, 2, H, ACT)).astype(np.float32),
                 rng.integers(0, 2, 64).astype(np.float32), None, demo=demo)
    cfg = RewardConfig(hidden=16, batch_size=128, epochs=1, early_stop_acc=1.0)
    trainer = RewardTrainer(RewardEnsemble(OBS, ACT, 3, 16, 2, seed=0), cfg,
                            SelectionConfig(method=method, keep_rate=0.5), torch.device("cpu"))
    stats = trainer.train_round(data)  # one minibatch of all 128 pairs, per model
    # all 64 demo pairs + ceil(0.5 * 64) of the labeller's, not ceil(0.5 * 128) of all
    assert stats.selected_frac == pytest.approx((64 + 32) / 128)
