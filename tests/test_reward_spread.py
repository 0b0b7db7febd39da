"""bench/reward_spread.py scores the reward SAC trained on: its pessimistic view of a checkpoint's
reward models gives back the rewards the run's replay buffer holds."""

import sys
from pathlib import Path

import numpy as np

from services.cli import main
from tests.train_helpers import write_tiny_train_config
from trend_core.runfolder import RunFolder

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "bench"))

import reward_spread  # noqa: E402


def test_its_pessimistic_reward_is_the_one_the_run_relabelled_its_replay_with(tmp_path, capsys):
    cfg = write_tiny_train_config(tmp_path / "tiny.toml", sac={"reward_pessimism": 1.0},
                                  train={"checkpoint_every": 300})
    run = tmp_path / "run"
    assert main(["train", "-c", str(cfg), "--run-dir", str(run), "--steps", "300", "--no-progress"]) == 0
    capsys.readouterr()
    path = RunFolder(run).latest_checkpoint()
    ck = RunFolder.load_checkpoint(path)
    learner = ck["learner"]
    view = reward_spread.SacView(learner, ck["config"])
    n = int(learner["counters"]["env_steps"])
    replay = learner["replay"]
    mean, pess, z = view(replay["obs"][:n], replay["act"][:n])
    # The last round relabelled the replay and every transition after it was stored with that same
    # reward: the pessimistic one, not the plain mean.
    np.testing.assert_allclose(pess, replay["reward"][:n], rtol=1e-5, atol=1e-5)
    assert np.abs(mean - replay["reward"][:n]).max() > 1e-3
    np.testing.assert_allclose(pess, z.mean(0) - z.std(0, ddof=1), rtol=1e-5, atol=1e-5)
    row = reward_spread.probe(path)
    assert row["beta"] == 1.0 and row["steps"] > 0
    assert all(-1 <= row[k] <= 1 for k in ("corr_mean", "corr_pessimistic", "corr_spread", "member_agreement"))
