"""reward.use_action = false: r_hat is a function of the state alone, everywhere the learner uses it
(relabelling, new transitions, the pessimistic reward), it still learns a state reward from labels, and
a run with it checkpoints and resumes; the default keeps PEBBLE's r_hat(s, a)."""

import numpy as np
import torch

from tests.segment_helpers import labelled_pairs, random_label_round
from trend_core.config import RewardConfig, SelectionConfig, load_config
from trend_core.learner import TrendLearner
from trend_core.reward import RewardEnsemble
from trend_core.reward_training import RewardTrainer

OBS, ACT, H = 6, 2, 10


def test_a_state_reward_ignores_the_action_in_every_forward_and_the_default_does_not():
    obs = torch.randn(4, H, OBS)
    act_a, act_b = torch.rand(4, H, ACT) * 2 - 1, torch.rand(4, H, ACT) * 2 - 1
    state = RewardEnsemble(OBS, ACT, 3, 16, 2, seed=0, use_action=False)
    assert state.layers[0].weight.shape[1] == OBS
    torch.testing.assert_close(state(obs, act_a), state(obs, act_b), rtol=0, atol=0)
    torch.testing.assert_close(state.members[1](obs, act_a), state.members[1](obs, act_b), rtol=0, atol=0)
    each = obs.unsqueeze(0).expand(3, -1, -1, -1)
    torch.testing.assert_close(state.forward_each(each, act_a.expand(3, -1, -1, -1)),
                               state.forward_each(each, act_b.expand(3, -1, -1, -1)), rtol=0, atol=0)
    both = RewardEnsemble(OBS, ACT, 3, 16, 2, seed=0)
    assert both.layers[0].weight.shape[1] == OBS + ACT
    assert not torch.allclose(both(obs, act_a), both(obs, act_b))


def test_a_state_reward_learns_to_rank_segments_by_a_reward_of_their_states():
    data, held = labelled_pairs(300, OBS, ACT, H, seed=0), labelled_pairs(100, OBS, ACT, H, seed=1)
    cfg = RewardConfig(hidden=32, layers=2, epochs=30, early_stop_acc=1.0, lr=3e-3, use_action=False)
    ens = RewardEnsemble(OBS, ACT, 3, 32, 2, seed=0, use_action=False)
    RewardTrainer(ens, cfg, SelectionConfig(method="none"), torch.device("cpu"), seed=0).train_round(data)
    with torch.no_grad():
        p = ens.preference_probs(torch.as_tensor(held.obs), torch.as_tensor(held.act)).mean(0).numpy()
    assert ((p > 0.5) == (held.y > 0.5)).mean() > 0.85  # held-out pairs (chance: 0.5)


def _learner(use_action: bool, pessimism: float) -> TrendLearner:
    cfg = load_config(environ={}, overrides={
        "reward": {"hidden": 16, "segment_length": H, "epochs": 2, "use_action": use_action},
        "query": {"per_round": 8, "budget": 64},
        "sac": {"hidden": 16, "batch_size": 8, "seed_steps": 0, "reward_normalize": "std",
                "reward_pessimism": pessimism},
        "bc": {"enabled": False}, "train": {"device": "cpu"}})
    return TrendLearner(cfg, OBS, ACT)


def test_the_learner_with_a_state_reward_gives_sac_the_same_reward_for_any_action_and_resumes():
    rng = np.random.default_rng(3)
    lrn = _learner(use_action=False, pessimism=1.0)
    random_label_round(lrn, rng, H, OBS, ACT)
    n = len(lrn.replay)
    obs = lrn.replay.obs[:n]
    other = rng.uniform(-1, 1, lrn.replay.act[:n].shape).astype(np.float32)
    relabelled = lrn.replay.reward[:n]
    np.testing.assert_allclose(relabelled, lrn.policy_reward(obs, other), rtol=1e-5, atol=1e-6)
    assert relabelled.std() > 0.5  # a state reward, not a constant: unit std over replay
    back = _learner(use_action=False, pessimism=1.0)
    back.load_state_dict(lrn.state_dict())
    np.testing.assert_array_equal(back.policy_reward(obs, other), lrn.policy_reward(obs, other))
