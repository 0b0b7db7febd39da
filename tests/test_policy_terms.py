"""The alpha schedule, the BC term, the SAC target and relabelling, on hand-computed cases."""

import numpy as np
import pytest
import torch

from trend_core.config import SACConfig
from trend_core.replay import ReplayBuffer, expert_fraction
from trend_core.sac import SAC, Actor, bc_loss, critic_target


@pytest.mark.parametrize("step,alpha", [(0, 0.5), (25_000, 0.375), (50_000, 0.25), (200_000, 0.25)])
def test_expert_fraction_decays_linearly_from_half_to_quarter_over_50k_steps(step, alpha):
    assert expert_fraction(step) == pytest.approx(alpha)


def test_bc_term_is_squared_distance_of_the_mean_action_summed_over_dims():
    actor = Actor(3, 4, hidden=8, layers=1, log_std_min=-5, log_std_max=2)
    with torch.no_grad():  # zero output layer: mean action tanh(0) = 0 for every state
        actor.net[-1].weight.zero_()
        actor.net[-1].bias.zero_()
    obs = torch.randn(2, 3)
    act = torch.tensor([[1.0, 0.0, 0.0, 0.0], [0.5, 0.5, 0.0, 0.0]])
    assert float(bc_loss(actor, obs, act).detach()) == pytest.approx((1.0 + 0.5) / 2)


def test_soft_bellman_target_uses_the_smaller_twin_and_the_entropy_bonus():
    target = critic_target(reward=torch.tensor([1.0, 1.0]), not_done=torch.tensor([1.0, 0.0]),
                           next_q=torch.tensor([[2.0, 2.0], [3.0, 3.0]]), next_log_prob=torch.tensor([0.5, 0.5]),
                           alpha=0.1, discount=0.99)
    assert target.tolist() == pytest.approx([1.0 + 0.99 * (2.0 - 0.05), 1.0])


def test_critic_regresses_onto_terminal_rewards():
    torch.manual_seed(0)
    sac = SAC(5, 2, SACConfig(hidden=32, layers=2), torch.device("cpu"))
    # Terminal transitions: the target is the reward itself, so the critic loss must fall.
    batch = {"obs": torch.randn(64, 5), "act": torch.rand(64, 2) * 2 - 1, "next_obs": torch.randn(64, 5),
             "not_done": torch.zeros(64)}
    batch["reward"] = batch["obs"][:, 0]
    first = sac.update(batch, batch["obs"])["critic_loss"]
    for _ in range(500):
        last = sac.update(batch, batch["obs"])["critic_loss"]
    assert last < 0.5 * first


def test_bc_regulariser_pulls_the_policy_to_the_demo_action():
    obs = torch.randn(64, 5)
    demo_act = torch.full((64, 2), 0.7)
    batch = {"obs": obs, "act": demo_act, "next_obs": obs, "reward": torch.zeros(64), "not_done": torch.ones(64)}
    dist = {}
    for lam in (0.0, 4.0):
        torch.manual_seed(0)
        sac = SAC(5, 2, SACConfig(hidden=32, layers=2), torch.device("cpu"))
        for _ in range(300):
            sac.update(batch, obs, obs, demo_act, lambda_bc=lam)
        with torch.no_grad():
            dist[lam] = float(bc_loss(sac.actor, obs, demo_act))
    assert dist[4.0] < 0.1 < dist[0.0]


def test_relabel_rewrites_every_stored_reward():
    buf = ReplayBuffer(2, 1, capacity=10)
    obs = np.arange(24, dtype=np.float32).reshape(12, 2)  # 12 > capacity: wraps around
    buf.add_batch(obs, np.ones((12, 1), np.float32), obs, np.zeros(12, np.float32), np.zeros(12, bool))
    buf.relabel(lambda o, a: o.sum(1) + a[:, 0], chunk=3)
    assert len(buf) == 10
    np.testing.assert_allclose(buf.reward, buf.obs.sum(1) + 1)


def test_pretrained_actor_imitates_demos():
    torch.manual_seed(0)
    sac = SAC(5, 2, SACConfig(hidden=32, layers=2), torch.device("cpu"))
    obs = torch.randn(200, 5)
    act = torch.tanh(obs[:, :2])
    losses = sac.pretrain_bc(obs, act, steps=300, lr=1e-3, batch=64)
    assert losses[-1] < 0.1 * losses[0]


def test_numpy_policy_used_by_actors_matches_the_torch_actor():
    from trend_core.sac import NumpyPolicy

    torch.manual_seed(0)
    actor = Actor(39, 4, hidden=64, layers=3, log_std_min=-5, log_std_max=2)
    obs = np.random.default_rng(0).standard_normal((5, 39)).astype(np.float32)
    npol = NumpyPolicy(actor.state_dict(), -5, 2)
    with torch.no_grad():
        mu, log_std = actor(torch.as_tensor(obs))
    np.testing.assert_allclose(npol.mean_action(obs), torch.tanh(mu).numpy(), atol=1e-5)
    np.testing.assert_allclose(npol._forward(obs)[1], log_std.numpy(), atol=1e-5)
    a = npol.sample(obs)
    assert a.shape == (5, 4) and np.abs(a).max() <= 1.0


def _bc_distance_after_updates(q_scale: float, q_normalize: bool) -> float:
    """BC distance to the demo action after 200 actor steps against a frozen critic scaled by q_scale."""
    torch.manual_seed(0)
    obs = torch.randn(64, 5)
    demo_act = torch.full((64, 2), 0.7)
    batch = {"obs": obs, "act": demo_act, "next_obs": obs, "reward": torch.zeros(64), "not_done": torch.ones(64)}
    sac = SAC(5, 2, SACConfig(hidden=32, layers=2, critic_lr=1e-12, init_temperature=1e-6), torch.device("cpu"))
    with torch.no_grad():  # the same critic landscape, q_scale times as tall
        sac.critic.out.weight.mul_(q_scale)
        sac.critic.out.bias.mul_(q_scale)
    for _ in range(200):
        sac.update(batch, obs, obs, demo_act, lambda_bc=4.0, q_normalize=q_normalize)
    with torch.no_grad():
        return float(bc_loss(sac.actor, obs, demo_act))


def test_q_normalisation_makes_the_bc_weight_independent_of_the_reward_scale():
    # Unnormalised, a 100x taller Q lets the RL term drown the BC term; normalised, the balance
    # between the two is the same at either scale.
    assert _bc_distance_after_updates(100.0, False) > 2 * _bc_distance_after_updates(1.0, False)
    same = _bc_distance_after_updates(1.0, True), _bc_distance_after_updates(100.0, True)
    assert same[1] == pytest.approx(same[0], rel=0.1)
