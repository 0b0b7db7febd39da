"""Is a run's policy exploiting r_hat, or failing to follow it? For each checkpoint given, roll out
the policy and the frozen BC policy (bc.prior_weight runs keep it) deterministically and print both
returns under the true reward and under the checkpoint's r_hat, with their success.

    policy's r_hat return above the BC policy's, true return / success below: r_hat is exploited
    policy's r_hat return below the BC policy's: SAC is not (yet) maximising r_hat

r_hat_return is the members' mean; r_sac_return the reward SAC trains on (sac.reward_pessimism's mean
minus spread of the standardised members, sac.reward_normalize), which can rank them otherwise;
r_sac_discounted that reward discounted by sac.discount from the first step (what SAC maximises: the
first ~100 steps weigh most), and for the online actor q_start, its critic's value of that first
step (what the critic should say, entropy bonus aside).

    .venv/bin/python scripts/r_hat_vs_bc.py RUN_DIR 60000 90000 [--episodes 8] [--per-episode]

--per-episode adds each episode's object position (obs[4:7]), final hand position (obs[:3]) and the
ensemble members' mean spread of r_hat: where a policy goes when it fails, and whether the members
agree that it is good there.

--expert adds Meta-World's scripted expert (the demonstrator), whose episodes succeed: whether r_hat
rates succeeding above the BC policy at all. Where the run keeps an averaged actor (sac.actor_avg_tau),
"averaged_policy" is the evaluated one and "policy" the online actor.

--retrain-epochs N also trains fresh reward models (same config, new seed) on all the checkpoint's
labels at once for N epochs and reports every rollout's r_hat under them too ("r_hat_fresh"): where
the run's own models and fresh ones disagree on the same labels, the error is in how the run's
models were trained (e.g. carried models rejecting labels against their belief), not in the labels.

--continue-epochs N instead trains the run's own models one more round on the same labels ("r_hat_fresh"
then holds them), with --set KEY=VALUE changes to the reward/selection config first (e.g.
reward.rewarm_each_round=true): a reward-training variant screened at the checkpoint where it matters,
in minutes instead of a whole run.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from trend_core.config import TrendConfig  # noqa: E402
from trend_core.envs import make_env, task_spec  # noqa: E402
from trend_core.learner import TrendLearner  # noqa: E402
from trend_core.reward import RewardEnsemble  # noqa: E402
from trend_core.reward_training import RewardTrainer  # noqa: E402
from trend_core.runfolder import RunFolder, config_sections  # noqa: E402


def rollouts(lrn: TrendLearner, actor, env, episodes: int, per_episode: bool = False,
             fresh: RewardEnsemble | None = None) -> dict:
    rows, detail, fresh_returns, sac_returns, q_starts, mc_starts = [], [], [], [], [], []
    for _ in range(episodes):
        obs, done, obs_l, act_l, ret, ok = env.reset(), False, [], [], 0.0, False
        while not done:
            with torch.no_grad():
                a = actor.mean_action(torch.as_tensor(obs).unsqueeze(0)).squeeze(0).numpy()
            obs_l.append(obs)
            act_l.append(a)
            obs, r, s, done = env.step(a)
            ret, ok = ret + r, ok or s
        o, a = torch.as_tensor(np.array(obs_l)), torch.as_tensor(np.array(act_l))
        with torch.no_grad():
            each = lrn.ensemble(o, a).numpy()  # (K, T) per-member rewards
            if fresh is not None:
                fresh_returns.append(float(fresh(o, a).mean(0).sum()))
        # what SAC trains on: pessimistic (sac.reward_pessimism) and normalised as the run's replay was
        r_sac = lrn.policy_reward(o.numpy(), a.numpy())
        sac_returns.append(float(r_sac.sum()))
        # the critic values the online actor's continuation: only for that actor's own rollouts is its
        # value of the first step comparable with the discounted return that followed
        if actor is lrn.sac.actor:
            with torch.no_grad():
                q_starts.append(float(lrn.sac.critic(o[:1], a[:1]).min(0).values))
        mc_starts.append(float((lrn.cfg.sac.discount ** np.arange(len(r_sac)) * r_sac).sum()))
        rows.append((ret, float(ok), float(each.mean(0).sum())))
        if per_episode:
            detail.append({"object": np.round(obs_l[0][4:7], 3).tolist(), "hand_end": np.round(obs[:3], 3).tolist(),
                           "success": bool(ok), "true_return": round(ret, 1),
                           "r_hat_return": round(float(each.mean(0).sum()), 1),
                           "member_spread": round(float(each.std(0).mean()), 4),
                           **({"r_hat_fresh": round(fresh_returns[-1], 1)} if fresh is not None else {})})
    true, success, hat = np.array(rows).mean(0)
    out = {"true_return": float(true), "success": float(success), "r_hat_return": float(hat),
           "r_sac_return": float(np.mean(sac_returns)), "r_sac_discounted": float(np.mean(mc_starts)),
           **({"q_start": float(np.mean(q_starts))} if q_starts else {})}
    if fresh is not None:
        out["r_hat_fresh_return"] = float(np.mean(fresh_returns))
    return {**out, "episodes": detail} if per_episode else out


class ScriptedExpert:
    """The task's scripted expert behind the actor's ``mean_action`` call (one observation a call)."""

    def __init__(self, task: str):
        from trend_core.demos import expert_policy

        self.policy = expert_policy(task)

    def mean_action(self, obs: torch.Tensor) -> torch.Tensor:
        a = self.policy.get_action(obs.squeeze(0).numpy().astype(np.float64))
        return torch.as_tensor(np.clip(a, -1, 1), dtype=torch.float32).unsqueeze(0)


def continued(lrn: TrendLearner, cfg: TrendConfig, epochs: int, sets: list[str]) -> tuple[RewardEnsemble, dict]:
    """The run's own reward models after one more round on its labels, with ``sets`` applied."""
    import copy

    from trend_core.config import _merge, parse_overrides

    new = TrendConfig.model_validate(_merge(cfg.model_dump(), parse_overrides(sets)))
    ensemble = copy.deepcopy(lrn.ensemble)
    trainer = RewardTrainer(ensemble, new.reward.model_copy(update={"epochs": epochs}), new.selection,
                            torch.device("cpu"), cfg.train.seed)
    trainer.load_state_dict(lrn.reward_trainer.state_dict())
    stats = trainer.train_round(lrn.prefs)
    return ensemble, {"continued": {"labels": len(lrn.prefs), "epochs": stats.epochs, "sets": sets,
                                    "clean_ratio": stats.clean_ratio}}


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("run_dir")
    p.add_argument("steps", type=int, nargs="+", help="checkpoints by env step")
    p.add_argument("--episodes", type=int, default=8)
    p.add_argument("--seed", type=int, default=1234, help="env seed of the rollouts (both policies alike)")
    p.add_argument("--per-episode", action="store_true", help="each episode's positions, returns and spread")
    p.add_argument("--expert", action="store_true", help="also roll out the scripted expert")
    p.add_argument("--retrain-epochs", type=int, default=0, help="also score under fresh models trained on "
                   "the checkpoint's labels for this many epochs (0: not)")
    p.add_argument("--continue-epochs", type=int, default=0, help="train the run's own models one more round "
                   "for this many epochs (with --set changes) and score under them")
    p.add_argument("--set", action="append", default=[], metavar="SECTION.KEY=VALUE",
                   help="reward.* / selection.* changes for --continue-epochs")
    args = p.parse_args()
    torch.set_num_threads(1)
    run = Path(args.run_dir)
    for step in args.steps:
        ck = RunFolder.load_checkpoint(run / "checkpoints" / f"ckpt_{step:09d}.pt")
        cfg = TrendConfig.model_validate(config_sections(ck["config"], TrendConfig))
        spec = task_spec(cfg.env.task)
        lrn = TrendLearner(cfg, spec.obs_dim, spec.act_dim, None, torch.device("cpu"))
        lrn.load_state_dict(ck["learner"])
        fresh, extra = None, {}
        if args.retrain_epochs:
            rc = cfg.reward
            fresh = RewardEnsemble(spec.obs_dim, spec.act_dim, rc.ensemble_size, rc.hidden, rc.layers,
                                   cfg.train.seed + 7919, rc.use_action)
            trainer = RewardTrainer(fresh, rc.model_copy(update={"epochs": args.retrain_epochs}), cfg.selection,
                                    torch.device("cpu"), cfg.train.seed + 7919)
            stats = trainer.train_round(lrn.prefs)
            extra = {"fresh_models": {"labels": len(lrn.prefs), "epochs": stats.epochs,
                                      "clean_ratio": stats.clean_ratio}}
        if args.continue_epochs:
            fresh, extra = continued(lrn, cfg, args.continue_epochs, args.set)
        out = {"env_steps": step, **extra,
               "policy": rollouts(lrn, lrn.sac.actor, make_env(cfg.env, args.seed), args.episodes,
                                  args.per_episode, fresh)}
        if lrn.sac.actor_avg is not None:
            out["averaged_policy"] = rollouts(lrn, lrn.sac.actor_avg, make_env(cfg.env, args.seed), args.episodes,
                                              args.per_episode, fresh)
        if args.expert:
            out["expert"] = rollouts(lrn, ScriptedExpert(cfg.env.task), make_env(cfg.env, args.seed),
                                     args.episodes, args.per_episode, fresh)
        if lrn.sac.prior is not None:
            out["bc_policy"] = rollouts(lrn, lrn.sac.prior, make_env(cfg.env, args.seed), args.episodes,
                                        args.per_episode, fresh)
        print(json.dumps(out), flush=True)


if __name__ == "__main__":
    main()
