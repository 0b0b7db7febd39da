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
    assert float(bc_loss(actor.mean_action(obs), act).detach()) == pytest.approx((1.0 + 0.5) / 2)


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
            dist[lam] = float(bc_loss(sac.actor.mean_action(obs), demo_act))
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
    # the in-place sampler draws exactly what the plain formula gives with the same generator
    ref, again = NumpyPolicy(actor.state_dict(), -5, 2, seed=3), NumpyPolicy(actor.state_dict(), -5, 2, seed=3)
    for rows in (obs, obs[0]):
        m, ls = ref._forward(rows)
        expect = np.tanh(m + np.exp(ls) * ref.rng.standard_normal(m.shape, dtype=np.float32))
        np.testing.assert_array_equal(again.sample(rows), expect)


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
        return float(bc_loss(sac.actor.mean_action(obs), demo_act))


def test_q_normalisation_makes_the_bc_weight_independent_of_the_reward_scale():
    # Unnormalised, a 100x taller Q lets the RL term drown the BC term; normalised, the balance
    # between the two is the same at either scale.
    assert _bc_distance_after_updates(100.0, False) > 2 * _bc_distance_after_updates(1.0, False)
    same = _bc_distance_after_updates(1.0, True), _bc_distance_after_updates(100.0, True)
    assert same[1] == pytest.approx(same[0], rel=0.1)


class _ConstCritic(torch.nn.Module):
    """Q(s, a) = -||a - best||^2 for both twins: the critic's favourite action is ``best``."""

    def __init__(self, best: torch.Tensor):
        super().__init__()
        self.best = best
        self.offset = torch.nn.Parameter(torch.zeros(()))  # something for the critic step to train

    def forward(self, obs: torch.Tensor, act: torch.Tensor) -> torch.Tensor:
        q = -((act - self.best) ** 2).sum(-1) + self.offset
        return torch.stack([q, q])


def test_q_filter_keeps_only_demo_states_where_the_critic_rates_the_demo_action_higher():
    from trend_core.sac import q_filter

    actor = Actor(3, 2, hidden=8, layers=1, log_std_min=-5, log_std_max=2)
    with torch.no_grad():  # the policy's mean action is 0 everywhere
        actor.net[-1].weight.zero_()
        actor.net[-1].bias.zero_()
    critic = _ConstCritic(torch.tensor([0.5, 0.5]))
    obs = torch.randn(3, 3)
    demo = torch.tensor([[0.5, 0.5], [0.9, -0.9], [0.2, 0.3]])  # better, worse, better than the policy's 0
    assert q_filter(critic, obs, demo, actor.mean_action(obs)).tolist() == [1.0, 0.0, 1.0]
    # the filtered BC term: rows that are kept, averaged over the whole demo batch
    keep = q_filter(critic, obs, demo, actor.mean_action(obs))
    expected = ((0.5**2 + 0.5**2) + 0 + (0.2**2 + 0.3**2)) / 3
    assert float(bc_loss(actor.mean_action(obs), demo, keep).detach()) == pytest.approx(expected)


def test_q_filtered_bc_lets_go_of_a_demo_the_critic_rates_below_the_policy():
    # The critic prefers action 0.7; the demo says -0.7. Unfiltered, lambda_BC = 4 pulls the policy
    # towards the demo; filtered, the demo is rated worse than the policy on every state and is
    # dropped, so the policy goes where the critic says.
    obs = torch.randn(64, 5)
    demo_act = torch.full((64, 2), -0.7)
    batch = {"obs": obs, "act": demo_act, "next_obs": obs, "reward": torch.zeros(64), "not_done": torch.ones(64)}
    final = {}
    for filt in (False, True):
        torch.manual_seed(0)
        sac = SAC(5, 2, SACConfig(hidden=32, layers=2, critic_lr=1e-12, init_temperature=1e-6), torch.device("cpu"))
        sac.critic = _ConstCritic(torch.tensor([0.7, 0.7]))
        sac.critic_opt = torch.optim.SGD(sac.critic.parameters(), lr=0.0)
        for _ in range(300):
            info = sac.update(batch, obs, obs, demo_act, lambda_bc=4.0, filter_bc=filt)
        with torch.no_grad():
            final[filt] = float(sac.actor.mean_action(obs).mean())
    assert final[False] < 0.1 and final[True] > 0.5
    assert float(info["bc_kept"]) == 0.0


def test_lambda_bc_schedule_is_linear_and_the_paper_constant_by_default():
    from trend_core.config import TrendConfig
    from trend_core.learner import TrendLearner

    cfg = TrendConfig.model_validate({"bc": {"lambda_bc": 4.0}, "sac": {"hidden": 8, "layers": 1},
                                      "reward": {"hidden": 8, "layers": 1}, "train": {"device": "cpu"}})
    lrn = TrendLearner(cfg, 5, 2)
    lrn.env_steps = 70_000
    assert lrn.lambda_bc() == 4.0
    cfg.bc.lambda_bc_end, cfg.bc.lambda_decay_steps = 1.0, 100_000
    assert lrn.lambda_bc() == pytest.approx(4.0 - 3.0 * 0.7)
    lrn.env_steps = 250_000
    assert lrn.lambda_bc() == pytest.approx(1.0)


def test_layernorm_critics_normalise_every_hidden_layer_per_twin():
    from trend_core.sac import TwinCritic

    torch.manual_seed(0)
    critic = TwinCritic(5, 2, hidden=16, layers=2, layernorm=True)
    seen = []
    critic.norms[1].register_forward_hook(lambda _m, _i, out: seen.append(out))
    with torch.no_grad():
        critic.norms[1].weight[1].mul_(3.0)  # twin 1's own affine scale
        q = critic(torch.randn(32, 5) * 100, torch.rand(32, 2))
    assert q.shape == (2, 32)
    h = seen[0]
    assert torch.allclose(h[0].std(-1, unbiased=False), torch.ones(32), atol=1e-3)
    assert torch.allclose(h[1].std(-1, unbiased=False), torch.full((32,), 3.0), atol=1e-2)
    plain = TwinCritic(5, 2, hidden=16, layers=2)
    assert plain.norms is None and set(critic.state_dict()) > set(plain.state_dict())


def test_oracle_expert_buffer_keeps_the_demos_simulator_reward():
    from trend_core.config import TrendConfig
    from trend_core.demos import Demos
    from trend_core.learner import TrendLearner

    rng = np.random.default_rng(0)
    demo = Demos("button-press-v3", [rng.standard_normal((11, 5)).astype(np.float32)],
                 [rng.uniform(-1, 1, (10, 2)).astype(np.float32)], [np.arange(10, dtype=np.float32)], [True], [0])
    for oracle, expected in ((True, np.arange(10)), (False, np.zeros(10))):
        cfg = TrendConfig.model_validate({"train": {"oracle_reward": oracle, "device": "cpu"},
                                          "sac": {"hidden": 8, "layers": 1}, "reward": {"hidden": 8, "layers": 1}})
        lrn = TrendLearner(cfg, 5, 2, demo)
        np.testing.assert_array_equal(lrn.expert.reward[:10], expected)


def test_actor_delay_keeps_the_actor_and_temperature_still_while_the_critic_learns():
    torch.manual_seed(0)
    sac = SAC(5, 2, SACConfig(hidden=16, layers=1, actor_delay_updates=3), torch.device("cpu"))
    batch = {"obs": torch.randn(32, 5), "act": torch.rand(32, 2) * 2 - 1, "next_obs": torch.randn(32, 5),
             "reward": torch.randn(32), "not_done": torch.ones(32)}
    actor0 = [p.detach().clone() for p in sac.actor.parameters()]
    critic0 = [p.detach().clone() for p in sac.critic.parameters()]
    alpha0 = float(sac.log_alpha)
    for _ in range(3):
        info = sac.update(batch, batch["obs"])
    assert "actor_loss" not in info and float(sac.log_alpha) == alpha0
    assert all(torch.equal(a, b) for a, b in zip(actor0, sac.actor.parameters(), strict=True))
    assert not all(torch.equal(a, b) for a, b in zip(critic0, sac.critic.parameters(), strict=True))
    info = sac.update(batch, batch["obs"])  # the fourth update moves the actor too
    assert "actor_loss" in info
    assert not all(torch.equal(a, b) for a, b in zip(actor0, sac.actor.parameters(), strict=True))


def _mean_action_after(prior_weight: float) -> tuple[float, float]:
    """(the policy's mean action on replay states, its value on demo states) after 300 updates against a
    critic that prefers 0.7, with the BC-pretrained prior at -0.7 and demo states elsewhere."""
    torch.manual_seed(0)
    replay_obs = torch.randn(64, 5) + 3.0  # the policy's own states, far from the demo's
    demo_obs, demo_act = torch.randn(64, 5) - 3.0, torch.full((64, 2), -0.7)
    sac = SAC(5, 2, SACConfig(hidden=32, layers=2, critic_lr=1e-12, init_temperature=1e-6), torch.device("cpu"))
    sac.pretrain_bc(torch.cat([replay_obs, demo_obs]), torch.full((128, 2), -0.7), steps=300, lr=1e-3, batch=128)
    sac.snapshot_prior()
    sac.critic = _ConstCritic(torch.tensor([0.7, 0.7]))
    sac.critic_opt = torch.optim.SGD(sac.critic.parameters(), lr=0.0)
    batch = {"obs": replay_obs, "act": demo_act, "next_obs": replay_obs, "reward": torch.zeros(64),
             "not_done": torch.ones(64)}
    for _ in range(300):
        info = sac.update(batch, replay_obs, demo_obs, demo_act, lambda_bc=4.0, prior_weight=prior_weight)
    assert ("prior_loss" in info) == (prior_weight > 0)
    with torch.no_grad():
        return float(sac.actor.mean_action(replay_obs).mean()), float(sac.actor.mean_action(demo_obs).mean())


def test_the_prior_term_holds_the_bc_policy_on_the_policys_own_states():
    # The demo term holds only the demo's states: without the prior the policy follows the critic to
    # 0.7 on its own states; with it, it stays near the BC policy's -0.7 there as well.
    free_replay, free_demo = _mean_action_after(0.0)
    held_replay, held_demo = _mean_action_after(10.0)
    assert free_demo < -0.5 and held_demo < -0.5  # the demo term holds the demo states either way
    assert free_replay > 0.5 and held_replay < -0.3


def test_the_prior_is_frozen_saved_and_restored_with_the_agent():
    torch.manual_seed(0)
    sac = SAC(5, 2, SACConfig(hidden=16, layers=1), torch.device("cpu"))
    assert sac.state_dict()["prior"] is None  # off: no prior, nothing extra in the checkpoint
    sac.snapshot_prior()
    batch = {"obs": torch.randn(32, 5), "act": torch.rand(32, 2) * 2 - 1, "next_obs": torch.randn(32, 5),
             "reward": torch.randn(32), "not_done": torch.ones(32)}
    prior0 = {k: v.clone() for k, v in sac.prior.state_dict().items()}
    for _ in range(5):
        sac.update(batch, batch["obs"], prior_weight=1.0)
    assert all(torch.equal(prior0[k], v) for k, v in sac.prior.state_dict().items())  # never trained
    other = SAC(5, 2, SACConfig(hidden=16, layers=1), torch.device("cpu"))
    other.load_state_dict(sac.state_dict())
    assert all(torch.equal(prior0[k], v) for k, v in other.prior.state_dict().items())


def test_the_learner_keeps_a_prior_only_when_the_prior_term_is_on():
    from trend_core.config import TrendConfig
    from trend_core.demos import Demos
    from trend_core.learner import TrendLearner

    rng = np.random.default_rng(0)
    demo = Demos("button-press-v3", [rng.standard_normal((11, 5)).astype(np.float32)],
                 [rng.uniform(-1, 1, (10, 2)).astype(np.float32)], [np.zeros(10, np.float32)], [True], [0])
    for weight, end in ((0.0, None), (2.0, None), (0.0, 1.0)):
        cfg = TrendConfig.model_validate({"bc": {"prior_weight": weight, "prior_weight_end": end,
                                                 "prior_decay_steps": 1000, "pretrain_steps": 5},
                                          "train": {"device": "cpu"}, "sac": {"hidden": 8, "layers": 1},
                                          "reward": {"hidden": 8, "layers": 1}})
        lrn = TrendLearner(cfg, 5, 2, demo)
        lrn.pretrain_bc()
        assert (lrn.sac.prior is not None) == (weight > 0 or end is not None)
        lrn.env_steps = 500
        assert lrn.prior_weight() == pytest.approx(weight if end is None else weight + (end - weight) * 0.5)


def test_a_released_prior_holds_its_floor_until_the_release_step_then_falls_to_zero():
    from trend_core.config import TrendConfig
    from trend_core.demos import Demos
    from trend_core.learner import TrendLearner

    rng = np.random.default_rng(0)
    demo = Demos("button-press-v3", [rng.standard_normal((11, 5)).astype(np.float32)],
                 [rng.uniform(-1, 1, (10, 2)).astype(np.float32)], [np.zeros(10, np.float32)], [True], [0])
    cfg = TrendConfig.model_validate({"bc": {"prior_weight": 1.0, "prior_weight_end": 0.1, "prior_decay_steps": 1000,
                                             "prior_release_at": 3000, "prior_release_steps": 2000,
                                             "pretrain_steps": 5},
                                      "train": {"device": "cpu"}, "sac": {"hidden": 8, "layers": 1},
                                      "reward": {"hidden": 8, "layers": 1}})
    lrn = TrendLearner(cfg, 5, 2, demo)
    expected = {0: 1.0, 500: 0.55, 1000: 0.1, 3000: 0.1, 4000: 0.05, 5000: 0.0, 9000: 0.0}
    for step, weight in expected.items():
        lrn.env_steps = step
        assert lrn.prior_weight() == pytest.approx(weight), step
    lrn.cfg = cfg.model_copy(update={"bc": cfg.bc.model_copy(update={"prior_release_to": 0.04})})
    for step, weight in {3000: 0.1, 4000: 0.07, 5000: 0.04, 9000: 0.04}.items():  # released to a lower floor
        lrn.env_steps = step
        assert lrn.prior_weight() == pytest.approx(weight), step


def _actor_grads_with_q_offset(offset: float, q_scale: str) -> list[torch.Tensor]:
    """The actor's gradient from the normalised SAC term when every Q-value is shifted by ``offset``."""
    from trend_core.config import SACConfig
    from trend_core.sac import SAC

    torch.manual_seed(0)
    sac = SAC(6, 2, SACConfig(hidden=16, layers=2), torch.device("cpu"))
    with torch.no_grad():
        sac.critic.out.bias += offset
    obs = torch.randn(64, 6, generator=torch.Generator().manual_seed(1))
    torch.manual_seed(2)  # the same action noise for every call
    out = sac._actor_loss(obs, None, None, torch.tensor(0.0), torch.tensor(0.0), torch.tensor(0.0),
                          True, False, False, q_scale == "std")
    return list(torch.autograd.grad(out["total"], list(sac.actor.parameters())))


def test_the_std_q_scale_makes_the_sac_term_blind_to_the_rewards_offset():
    # A preference reward's offset is arbitrary: with q_scale="std" adding a constant to every Q-value
    # leaves the normalised actor gradient as it was; TD3+BC's mean |Q| shrinks it.
    for q_scale, same in (("std", True), ("mean_abs", False)):
        base, shifted = _actor_grads_with_q_offset(0.0, q_scale), _actor_grads_with_q_offset(50.0, q_scale)
        close = all(torch.allclose(a, b, rtol=1e-3, atol=1e-6) for a, b in zip(base, shifted, strict=True))
        assert close == same, q_scale
