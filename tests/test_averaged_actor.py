"""sac.actor_avg_tau (a Polyak-averaged actor as the evaluated policy) and bc.prior_anchor = "averaged"."""

import json

import pytest
import torch
from pydantic import ValidationError

from trend_core.config import SACConfig, TrendConfig, load_config
from trend_core.driver import Trainer
from trend_core.evaluation import evaluate, evaluate_checkpoint, load_policy, scheduled_eval_env
from trend_core.runfolder import RunFolder
from trend_core.sac import SAC

from .test_policy_terms import _ConstCritic


def _batch(seed: int = 0) -> dict[str, torch.Tensor]:
    g = torch.Generator().manual_seed(seed)
    return {"obs": torch.randn(32, 5, generator=g), "act": torch.rand(32, 2, generator=g) * 2 - 1,
            "next_obs": torch.randn(32, 5, generator=g), "reward": torch.randn(32, generator=g),
            "not_done": torch.ones(32)}


def _agent(tau: float, anchor: str = "bc") -> SAC:
    torch.manual_seed(0)
    sac = SAC(5, 2, SACConfig(hidden=16, layers=1, actor_avg_tau=tau), torch.device("cpu"), prior_anchor=anchor)
    obs = torch.randn(64, 5)
    sac.pretrain_bc(obs, torch.full((64, 2), -0.5), steps=20, lr=1e-3, batch=64)
    sac.snapshot_prior()
    return sac


def test_the_averaged_actor_starts_at_the_pretrained_actor_and_moves_tau_of_the_way_each_step():
    sac = _agent(0.1)
    assert all(torch.equal(a, b) for a, b in zip(sac.actor.parameters(), sac.actor_avg.parameters(), strict=True))
    before = [p.detach().clone() for p in sac.actor_avg.parameters()]
    sac.update(_batch(), _batch()["obs"])
    for avg0, avg, act in zip(before, sac.actor_avg.parameters(), sac.actor.parameters(), strict=True):
        assert torch.allclose(avg, avg0 + 0.1 * (act.detach() - avg0), atol=1e-7)
        assert not torch.equal(avg, act)  # it lags the actor


def test_averaging_for_evaluation_leaves_the_online_actors_training_bit_identical():
    plain, averaged = _agent(0.0), _agent(0.05)
    assert plain.actor_avg is None
    for sac in (plain, averaged):
        torch.manual_seed(1)  # the actor samples from torch's global generator
        for i in range(20):
            b = _batch(i)
            sac.update(b, b["obs"], b["obs"], b["act"], lambda_bc=4.0, prior_weight=0.5)
    assert all(torch.equal(a, b) for a, b in zip(plain.actor.parameters(), averaged.actor.parameters(), strict=True))
    assert all(torch.equal(a, b) for a, b in zip(plain.critic.parameters(), averaged.critic.parameters(), strict=True))


def test_deterministic_actions_come_from_the_averaged_actor_and_sampled_ones_from_the_online_actor():
    sac = _agent(0.01)
    for i in range(10):
        sac.update(_batch(i), _batch(i)["obs"])
    obs = torch.randn(5)
    with torch.no_grad():
        want_eval = sac.actor_avg.mean_action(obs.unsqueeze(0)).squeeze(0).numpy()
        online = sac.actor.mean_action(obs.unsqueeze(0)).squeeze(0).numpy()
    got = sac.act(obs.numpy(), deterministic=True)
    assert got.tolist() == pytest.approx(want_eval.tolist(), abs=1e-6)
    assert got.tolist() != pytest.approx(online.tolist(), abs=1e-4)
    torch.manual_seed(5)
    sampled = sac.act(obs.numpy())
    torch.manual_seed(5)
    with torch.no_grad():
        want_sampled = sac.actor.sample(obs.unsqueeze(0))[0].squeeze(0).numpy()
    assert sampled.tolist() == pytest.approx(want_sampled.tolist(), abs=1e-6)


def _policy_after(anchor: str, tau: float, prior_weight: float, updates: int = 300,
                  frozen_weight: float = 0.0) -> float:
    """The policy's mean action on its own states after ``updates`` steps against a critic whose
    favourite action is 0.7, starting from a BC policy at -0.7 (see test_policy_terms)."""
    torch.manual_seed(0)
    obs = torch.randn(64, 5) + 3.0
    sac = SAC(5, 2, SACConfig(hidden=32, layers=2, critic_lr=1e-12, init_temperature=1e-6, actor_avg_tau=tau),
              torch.device("cpu"), prior_anchor=anchor)
    sac.pretrain_bc(obs, torch.full((64, 2), -0.7), steps=300, lr=1e-3, batch=64)
    sac.snapshot_prior()
    sac.critic = _ConstCritic(torch.tensor([0.7, 0.7]))
    sac.critic_opt = torch.optim.SGD(sac.critic.parameters(), lr=0.0)
    batch = {"obs": obs, "act": torch.zeros(64, 2), "next_obs": obs, "reward": torch.zeros(64),
             "not_done": torch.ones(64)}
    for _ in range(updates):
        if frozen_weight:  # the frozen pull is a term of the actor's BC loss graph, as in the learner
            sac.update(batch, obs, obs, torch.full((64, 2), -0.7), lambda_bc=1e-9, prior_weight=prior_weight,
                       frozen_prior_weight=frozen_weight)
        else:
            sac.update(batch, obs, prior_weight=prior_weight)
    with torch.no_grad():
        return float(sac.actor.mean_action(obs).mean())


def test_an_averaged_anchor_lets_the_policy_move_where_a_frozen_bc_anchor_holds_it():
    free = _policy_after("bc", 0.02, prior_weight=0.0)
    held_by_bc = _policy_after("bc", 0.02, prior_weight=3.0)
    held_by_average = _policy_after("averaged", 0.02, prior_weight=3.0)
    assert free > 0.5  # the critic alone takes the policy to its favourite action, 0.7
    assert held_by_bc < -0.3  # the frozen BC policy holds it near -0.7
    # The anchor follows the policy: the same pull slows the policy but lets it go.
    assert 0.3 < held_by_average < free


def test_a_frozen_prior_beside_the_moving_anchor_keeps_the_policy_nearer_the_bc_policy():
    held_by_average = _policy_after("averaged", 0.02, prior_weight=3.0, frozen_weight=1e-12)
    with_floor = _policy_after("averaged", 0.02, prior_weight=3.0, frozen_weight=1.0)
    assert held_by_average > 0.3  # as above: the moving anchor alone lets the policy go
    # The fixed pull towards the BC policy (-0.7) leaves it between the two, nearer BC than before.
    assert -0.7 < with_floor < held_by_average - 0.2


def test_a_frozen_prior_weight_needs_the_moving_anchor():
    with pytest.raises(ValidationError, match="frozen_prior_weight.*prior_anchor"):
        TrendConfig.model_validate({"bc": {"frozen_prior_weight": 0.02}})
    cfg = TrendConfig.model_validate({"bc": {"prior_anchor": "averaged", "frozen_prior_weight": 0.02},
                                      "sac": {"actor_avg_tau": 0.001}})
    assert cfg.bc.frozen_prior_weight == 0.02


def test_the_averaged_actor_is_saved_and_a_checkpoint_without_one_starts_it_at_the_actor():
    sac = _agent(0.1)
    for i in range(5):
        sac.update(_batch(i), _batch(i)["obs"])
    state = sac.state_dict()
    other = _agent(0.1)
    other.load_state_dict(state)
    assert all(torch.equal(a, b) for a, b in zip(sac.actor_avg.parameters(), other.actor_avg.parameters(),
                                                 strict=True))
    old = {k: v for k, v in state.items() if k != "actor_avg"}  # from before averaging was on
    other.load_state_dict(old)
    assert all(torch.equal(a, b) for a, b in zip(other.actor.parameters(), other.actor_avg.parameters(), strict=True))
    assert _agent(0.0).state_dict()["actor_avg"] is None


def test_an_averaged_anchor_without_averaging_is_a_config_error_naming_both_keys():
    with pytest.raises(ValidationError, match="prior_anchor.*actor_avg_tau"):
        TrendConfig.model_validate({"bc": {"prior_anchor": "averaged"}})
    cfg = TrendConfig.model_validate({"bc": {"prior_anchor": "averaged"}, "sac": {"actor_avg_tau": 0.001}})
    assert cfg.bc.prior_anchor == "averaged"


def test_a_run_evaluates_its_averaged_actor_and_trend_eval_can_score_the_online_one(tmp_path):
    from .test_replay_and_eval import TINY

    over = json.loads(json.dumps(TINY))
    over["sac"].update(actor_avg_tau=0.05)
    over["bc"].update(prior_weight=1.0, prior_anchor="averaged")
    cfg = load_config(environ={}, overrides=over)
    trainer = Trainer(cfg, tmp_path, progress=False)
    final = trainer.train()
    trainer.close()
    ckpt = RunFolder(tmp_path).latest_checkpoint()
    averaged = evaluate_checkpoint(ckpt, episodes=2, seed=11)
    online = evaluate_checkpoint(ckpt, episodes=2, seed=11, online=True)
    assert averaged["policy"] == "averaged" and online["policy"] == "online"
    assert averaged["mean_return"] != pytest.approx(online["mean_return"], abs=1e-6)
    # The run's final evaluation scored the averaged actor: replayed on a fresh copy of its env, after
    # the episodes its evaluation at step 0 played (an episode's start does not depend on the policy).
    for online_actor, same in ((False, True), (True, False)):
        _, learner, _ = load_policy(ckpt, online=online_actor)
        env = scheduled_eval_env(cfg)
        evaluate(learner, env, cfg.train.eval_episodes)
        ret = evaluate(learner, env, cfg.train.eval_episodes)["mean_return"]
        env.close()
        assert (ret == pytest.approx(final["mean_return"], abs=1e-9)) == same
    state = RunFolder.load_checkpoint(ckpt)["learner"]["sac"]
    assert state["actor_avg"] is not None and state["prior"] is not None


def test_the_learner_publishes_the_averaged_actor_for_eval_actors_only_when_it_keeps_one():
    import io

    from trend_core.learner import TrendLearner

    for tau in (0.0, 0.1):
        cfg = TrendConfig.model_validate({"sac": {"hidden": 8, "layers": 1, "actor_avg_tau": tau},
                                          "reward": {"hidden": 8, "layers": 1}, "train": {"device": "cpu"}})
        lrn = TrendLearner(cfg, 5, 2)
        sent = lrn.eval_policy_weights()
        if tau == 0:
            assert sent == b""
            continue
        with torch.no_grad():
            for p in lrn.sac.actor_avg.parameters():
                p.add_(1.0)  # make it differ from the acting actor
        state = torch.load(io.BytesIO(lrn.eval_policy_weights()), weights_only=True)
        assert all(torch.equal(state[k], v) for k, v in lrn.sac.actor_avg.state_dict().items())
        acting = torch.load(io.BytesIO(lrn.policy_weights()[1]), weights_only=True)
        assert not torch.equal(acting["net.0.weight"], state["net.0.weight"])
