"""Bradley-Terry preference loss (paper eqs. 1-2) on hand-computed cases."""

import math

import torch

from trend_core.reward import RewardEnsemble, preference_loss, prob_second_preferred, segment_returns


def test_bradley_terry_loss_matches_hand_computation():
    returns = torch.tensor([[1.0, 0.0], [1.0, 0.0], [1.0, 0.0], [2.0, 2.0]])
    y = torch.tensor([0.0, 1.0, 0.5, 1.0])
    got = preference_loss(returns, y)
    # sigma_0 preferred with returns (1, 0): -ln(e/(e+1)) = ln(1 + e^-1)
    want = [math.log(1 + math.exp(-1)), math.log(1 + math.exp(1)),
            0.5 * (math.log(1 + math.exp(-1)) + math.log(1 + math.exp(1))), math.log(2)]
    assert torch.allclose(got, torch.tensor(want), atol=1e-6)


def test_preference_probability_is_softmax_of_segment_returns():
    p = prob_second_preferred(torch.tensor([[0.0, math.log(3.0)]]))
    assert abs(float(p) - 0.75) < 1e-6


def test_segment_return_is_the_sum_of_per_step_rewards():
    ens = RewardEnsemble(3, 2, k=1, hidden=8, layers=1, seed=0)
    obs, act = torch.randn(4, 2, 5, 3), torch.randn(4, 2, 5, 2)
    per_step = ens.members[0](obs, act)
    assert torch.allclose(segment_returns(ens.members[0], obs, act), per_step.sum(-1))
    assert per_step.abs().max() <= 1.0  # tanh output


def test_ensemble_members_start_different_and_reproducibly():
    a = RewardEnsemble(3, 2, k=3, hidden=8, layers=2, seed=5)
    b = RewardEnsemble(3, 2, k=3, hidden=8, layers=2, seed=5)
    x, u = torch.randn(10, 3), torch.randn(10, 2)
    outs = [m(x, u) for m in a.members]
    assert not torch.allclose(outs[0], outs[1]) and not torch.allclose(outs[1], outs[2])
    for ma, mb in zip(a.members, b.members, strict=True):
        assert torch.equal(ma(x, u), mb(x, u))
