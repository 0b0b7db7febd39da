"""Same algorithm either way: `trend up` with one actor and lockstep credits against `trend train`."""

from __future__ import annotations

import numpy as np
import pytest

from services.config import load_service_config
from services.launcher import Launcher
from tests.svc_helpers import metrics, status, write_config
from trend_core.driver import Trainer
from trend_core.runfolder import RunFolder

pytestmark = pytest.mark.slow
STEPS = 1500
# One run against one run, returns are a seed's spread apart: the service's rollouts draw action noise
# from the actor's own generator. `trend train` alone spreads 15% (std/mean) from seed to seed here,
# and seed 0's reference is its lowest draw: seven `trend up` runs of it came out 4.7-19.1% above.
# The 10% comparison is made where it means something, over seeds: bench/parity.py (8 seeds: mean
# returns 68.6 up vs 68.8 train, bench/results/parity_full.json). This bound only catches a broken
# service.
RETURN_TOLERANCE = 0.35


def test_trend_up_with_one_lockstep_actor_matches_trend_train(tmp_path):
    # Slack of one 20-step segment: lockstep. Labels get 30 s, not the helper's 5: on a cold start the
    # first round's answers once took longer (4 of 20 in 5 s), and this test needs every one of them.
    # Rounds trained inline: the loop waits for each, as `trend train` does.
    conf = write_config(tmp_path / "c.toml", steps=STEPS, slack=20, label_timeout=30, reward_training="inline")
    la = Launcher(str(conf), tmp_path / "up", actors=1, steps=STEPS, extra_env={"MUJOCO_GL": "egl"})
    assert la.run(display=False, max_wall_s=240) == 0
    up = status(la.run_dir)

    cfg = load_service_config(conf, environ={})
    tr = Trainer(cfg, tmp_path / "train", progress=False)
    summary = tr.train()
    tr.close()

    # The schedule is the same (TrendLearner's, in both): one update per env step after the seed
    # steps, a round every query.interval_steps counted from the step the last one was asked at, with
    # query.per_round queries each, none at the very last step.
    assert up["env_steps"] == summary["env_steps"] == STEPS
    assert up["updates"] == summary["updates"] == STEPS - cfg.sac.seed_steps
    assert up["labels"] == summary["labels"]
    rounds_up, rounds_train = metrics(la.run_dir, "reward"), RunFolder(tmp_path / "train").read_metrics("reward")
    asked_train = [r["asked_at"] for r in rounds_train]
    assert asked_train == list(range(cfg.sac.seed_steps, STEPS, cfg.query.interval_steps))
    assert [r["asked_at"] for r in rounds_up] == asked_train
    assert [r["labels_total"] for r in rounds_up] == [r["labels_total"] for r in rounds_train]
    # Both evaluate the final policy, on the same env seed and episode count.
    final_up = [e for e in metrics(la.run_dir, "eval") if e.get("final")]
    assert [e["env_steps"] for e in final_up] == [STEPS]
    assert final_up[0]["episodes"] == cfg.train.eval_episodes
    assert RunFolder(tmp_path / "train").read_metrics("eval")[-1]["env_steps"] == STEPS
    assert up["success_rate"] == final_up[0]["success_rate"]
    # Results agree within the spread of one seed: rollouts differ (the actor samples with its own
    # generator), so compare mean true episode return and reward-model fit, not exact numbers.
    ret_up = np.mean([r["episode_return"] for r in metrics(la.run_dir, "train")])
    ret_train = np.mean([r["episode_return"] for r in RunFolder(tmp_path / "train").read_metrics("train")])
    acc_up = np.mean([r["reward_acc"] for r in rounds_up])
    acc_train = np.mean([r["reward_acc"] for r in rounds_train])
    print(f"parity: return up {ret_up:.1f} vs train {ret_train:.1f} ({abs(ret_up - ret_train) / ret_train:.1%}); "
          f"reward acc {acc_up:.3f} vs {acc_train:.3f}")
    assert abs(ret_up - ret_train) / max(ret_train, 1e-6) < RETURN_TOLERANCE, (ret_up, ret_train)
    assert abs(acc_up - acc_train) < 0.10, (acc_up, acc_train)
