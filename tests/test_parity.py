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


def test_trend_up_with_one_lockstep_actor_matches_trend_train(tmp_path):
    # Slack of one 20-step segment: lockstep. Labels get 30 s, not the helper's 5: on a cold start the
    # first round's answers once took longer (4 of 20 in 5 s), and this test needs every one of them.
    conf = write_config(tmp_path / "c.toml", steps=STEPS, slack=20, label_timeout=30)
    la = Launcher(str(conf), tmp_path / "up", actors=1, steps=STEPS, extra_env={"MUJOCO_GL": "egl"})
    assert la.run(display=False, max_wall_s=240) == 0
    up = status(la.run_dir)

    cfg = load_service_config(conf, environ={})
    tr = Trainer(cfg, tmp_path / "train", progress=False)
    summary = tr.train()
    tr.close()

    # The schedule is the same: one update per env step after the seed steps, rounds every
    # num_interact steps with reward_batch queries each.
    assert up["env_steps"] == summary["env_steps"] == STEPS
    assert up["updates"] == summary["updates"] == STEPS - cfg.sac.seed_steps
    assert up["labels"] == summary["labels"]
    # Round by round, each trained on as many labels. (The env step a round is asked at is not
    # compared: the service asks one segment later whenever the actor used its credit slack before
    # the round opened or while its labels came, and the next round is due num_interact steps after
    # a round closes — a drift of up to credit_slack a round, in trend_core's schedule; reported.)
    rounds_up, rounds_train = metrics(la.run_dir, "reward"), RunFolder(tmp_path / "train").read_metrics("reward")
    assert [r["labels_total"] for r in rounds_up] == [r["labels_total"] for r in rounds_train]
    # Results agree within the spread of one seed: rollouts differ (the actor samples with its own
    # generator), so compare mean true episode return and reward-model fit, not exact numbers. Measured
    # over eight runs of the services against the (deterministic) reference: returns 15-18% apart, once
    # 33%; mean reward accuracy 0.013-0.078 apart. Neither bound can be tighter than that spread.
    ret_up = np.mean([r["episode_return"] for r in metrics(la.run_dir, "train")])
    ret_train = np.mean([r["episode_return"] for r in RunFolder(tmp_path / "train").read_metrics("train")])
    assert abs(ret_up - ret_train) / max(ret_train, 1e-6) < 0.35, (ret_up, ret_train)
    acc_up = np.mean([r["reward_acc"] for r in rounds_up])
    acc_train = np.mean([r["reward_acc"] for r in rounds_train])
    assert abs(acc_up - acc_train) < 0.10, (acc_up, acc_train)
    print(f"parity: return up {ret_up:.1f} vs train {ret_train:.1f}; reward acc {acc_up:.3f} vs {acc_train:.3f}")
