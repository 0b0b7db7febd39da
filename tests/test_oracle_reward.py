"""train.oracle_reward: the benchmark's ceiling - SAC on the simulator's reward, no queries."""

import numpy as np

from trend_core.config import load_config
from trend_core.learner import TrendLearner
from trend_core.segments import Segment

OBS, ACT, H = 6, 2, 10


def _learner(oracle: bool) -> TrendLearner:
    cfg = load_config(environ={}, overrides={
        "reward": {"hidden": 16, "segment_length": H}, "query": {"per_round": 4},
        "sac": {"hidden": 16, "batch_size": 8, "seed_steps": 20}, "bc": {"enabled": False},
        "train": {"device": "cpu", "oracle_reward": oracle}})
    return TrendLearner(cfg, OBS, ACT)


def _segment(rng: np.random.Generator, episode: int) -> Segment:
    return Segment(obs=rng.normal(size=(H + 1, OBS)).astype(np.float32),
                   actions=rng.uniform(-1, 1, (H, ACT)).astype(np.float32),
                   rewards=rng.uniform(0, 10, H).astype(np.float32), successes=np.zeros(H, bool),
                   terminals=np.zeros(H, bool), episode=episode)


def test_oracle_learner_trains_on_the_true_reward_and_never_asks():
    rng = np.random.default_rng(0)
    lrn = _learner(True)
    segs = [_segment(rng, e) for e in range(3)]
    for s in segs:
        lrn.add_segment(s)
    np.testing.assert_array_equal(lrn.replay.reward[:3 * H], np.concatenate([s.rewards for s in segs]))
    assert not lrn.round_due() and lrn.ready_to_update()
    assert np.isfinite(lrn.update()["critic_loss"])


def test_learned_reward_learner_waits_for_its_first_round():
    rng = np.random.default_rng(0)
    lrn = _learner(False)
    for e in range(3):
        lrn.add_segment(_segment(rng, e))
    assert lrn.round_due() and not lrn.ready_to_update()
    assert not np.allclose(lrn.replay.reward[:H], _segment(np.random.default_rng(0), 0).rewards)
