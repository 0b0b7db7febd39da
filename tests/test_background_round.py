"""A reward round trained on another thread (the learner service's learner.reward_training =
"background") lands the very reward an inline round trains, while SAC updates and new data go on
against the reward from before the round."""

import threading

import numpy as np
import pytest
import torch

from tests.segment_helpers import random_segment
from trend_core.config import load_config
from trend_core.learner import TrendLearner
from trend_core.segments import Segment

OBS, ACT, H = 6, 2, 10


def _learner(reinit: bool = False) -> TrendLearner:
    cfg = load_config(environ={}, overrides={
        "reward": {"hidden": 16, "segment_length": H, "epochs": 3, "early_stop_acc": 1.0,
                   "reinit_each_round": reinit},
        "query": {"per_round": 8, "budget": 64},
        "sac": {"hidden": 16, "batch_size": 8, "seed_steps": 0, "reward_normalize": "std"},
        "bc": {"enabled": False},
        "train": {"device": "cpu"}})
    return TrendLearner(cfg, OBS, ACT)


def _segment(rng: np.random.Generator, episode: int) -> Segment:
    return random_segment(rng, episode, H, OBS, ACT)


def _ask_and_label(lrn: TrendLearner, rng: np.random.Generator, episodes: range) -> None:
    for e in episodes:
        lrn.add_segment(_segment(rng, e))
    queries = lrn.make_queries()
    lrn.add_labels({q.query_id: float(rng.integers(0, 2)) for q in queries})


def _weights(lrn: TrendLearner) -> list[torch.Tensor]:
    return [p.detach().clone() for p in lrn.ensemble.parameters()]


@pytest.mark.parametrize("reinit", [False, True])
def test_a_round_on_another_thread_lands_the_reward_an_inline_round_trains(reinit):
    inline, bg = _learner(reinit), _learner(reinit)
    for lrn in (inline, bg):  # the same first round, inline in both
        _ask_and_label(lrn, np.random.default_rng(0), range(6))
        lrn.train_reward()
    rng_i, rng_b = np.random.default_rng(1), np.random.default_rng(1)
    _ask_and_label(inline, rng_i, range(6, 12))
    _ask_and_label(bg, rng_b, range(6, 12))
    inline_stats = inline.train_reward()

    before = _weights(bg)
    old_reward = bg.ensemble.reward  # the ensemble's values now: what r_hat must stay until it lands
    probe = _segment(np.random.default_rng(5), 99)
    expected_old = old_reward(torch.as_tensor(probe.obs[:-1]), torch.as_tensor(probe.actions)).numpy()
    train = bg.start_reward(background=True)
    result: dict = {}
    worker = threading.Thread(target=lambda: result.update(stats=train()))
    worker.start()
    # Meanwhile: SAC updates and new data, scored by the reward from before the round.
    for _ in range(20):
        bg.update()
    _ask_and_label(bg, rng_b, range(12, 14))  # labels that come during the round wait for the next
    n = len(bg.replay)
    bg.add_segment(probe)
    shift, scale = bg.reward_norm
    np.testing.assert_allclose(bg.replay.reward[n:n + H], (expected_old - shift) / scale, rtol=1e-5, atol=1e-6)
    with pytest.raises(RuntimeError, match="open"):
        bg.state_dict()  # no checkpoint of a half-trained round
    worker.join()
    stats = bg.land_reward(result["stats"])

    assert stats.labels == inline_stats.labels == 16 < len(bg.prefs)
    assert stats.epoch_clean_ratio == inline_stats.epoch_clean_ratio
    for a, b, old in zip(_weights(bg), _weights(inline), before, strict=True):
        assert torch.equal(a, b) and not torch.equal(a, old)
    # Landed: r_hat is the new reward, replay relabelled with it.
    np.testing.assert_allclose(bg.reward_of(probe.obs[:-1], probe.actions),
                               inline.reward_of(probe.obs[:-1], probe.actions), rtol=0, atol=0)
    r = bg.replay.reward[: len(bg.replay)]
    assert abs(r.mean()) < 1e-4 and r.std() == pytest.approx(1.0, rel=1e-3)
    assert bg.reward_rounds == inline.reward_rounds == 2
    bg.state_dict()  # and checkpoints again


def test_a_second_round_cannot_open_before_the_first_lands():
    lrn = _learner()
    _ask_and_label(lrn, np.random.default_rng(0), range(6))
    lrn.train_reward()
    lrn.start_reward(background=True)
    with pytest.raises(RuntimeError, match="already open"):
        lrn.start_reward(background=True)
