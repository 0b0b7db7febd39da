"""reward.max_round_pairs: carried rounds train as many whole epochs as fit the cap; fresh models
always train reward.epochs."""

import torch

from tests.segment_helpers import labelled_pairs
from trend_core.config import RewardConfig, SelectionConfig
from trend_core.reward import RewardEnsemble
from trend_core.reward_training import PreferenceDataset, RewardTrainer

OBS, ACT, H = 5, 2, 8


def _data(n: int, seed: int = 0) -> PreferenceDataset:
    return labelled_pairs(n, OBS, ACT, H, seed)


def _trainer(cap: int, **reward) -> RewardTrainer:
    cfg = RewardConfig(hidden=16, batch_size=16, epochs=6, early_stop_acc=1.0, max_round_pairs=cap, **reward)
    ens = RewardEnsemble(OBS, ACT, 3, 16, 2, seed=0)
    return RewardTrainer(ens, cfg, SelectionConfig(method="tri"), torch.device("cpu"), seed=0)


def test_carried_rounds_train_the_whole_epochs_that_fit_the_cap():
    t = _trainer(cap=100)
    assert t.train_round(_data(40)).epochs == 6  # the first round: fresh models, every epoch
    assert t.train_round(_data(40)).epochs == 2  # 100 / 40 -> 2 epochs
    assert t.train_round(_data(60)).epochs == 2  # 100 / 60 -> 2
    assert t.train_round(_data(150)).epochs == 1  # more labels than the cap: one pass, never zero
    assert t.epochs_done == 6 + 2 + 2 + 1


def test_fresh_models_and_no_cap_train_every_epoch():
    data = _data(40)
    for t in (_trainer(cap=100, reinit_each_round=True), _trainer(cap=0)):
        assert [t.train_round(data).epochs for _ in range(3)] == [6, 6, 6]
    every_other = _trainer(cap=100, reinit_every=2)
    assert [every_other.train_round(data).epochs for _ in range(4)] == [6, 2, 6, 2]


def test_a_cap_above_every_round_changes_nothing():
    data = _data(40)
    capped, plain = _trainer(cap=10_000), _trainer(cap=0)
    for t in (capped, plain):
        t.train_round(data)
        t.train_round(data)
    for a, b in zip(capped.ensemble.parameters(), plain.ensemble.parameters(), strict=True):
        assert torch.equal(a, b)


def _train_rounds(tmp_path, extra: list[str]) -> list[dict]:
    """The reward rounds a small `trend train` run logs, with these --set items on top."""
    import json
    import subprocess
    import sys
    from pathlib import Path

    root = Path(__file__).resolve().parents[1]
    sets = ["train.torch_threads=1", "env.episode_length=100", "train.eval_every=1000", "train.eval_episodes=1",
            "sac.seed_steps=200", "query.interval_steps=200", "query.per_round=20", "bc.pretrain_steps=50",
            "sac.batch_size=32", "sac.compile=false", "reward.compile=false", "reward.epochs=4",
            "reward.max_round_pairs=40", "reward.reinit_each_round=false", "reward.early_stop_acc=1.0",
            "train.checkpoint_every=100000", *extra]
    args = [sys.executable, "-m", "services.cli", "train", "-c", str(root / "configs/protocol-base.toml"),
            "--run-dir", str(tmp_path / "run"), "--steps", "800", "--no-progress"]
    for s in sets:
        args += ["--set", s]
    subprocess.run(args, cwd=root, check=True, capture_output=True, timeout=600)
    return [json.loads(line) for line in (tmp_path / "run" / "metrics.jsonl").read_text().splitlines()
            if json.loads(line)["kind"] == "reward"]


def test_trend_train_caps_its_carried_rounds(tmp_path):
    """The key reaches the process that trains: a small `trend train` run logs capped rounds."""
    rounds = _train_rounds(tmp_path, [])
    # 20, 40, 60 labels: the first round fresh (4 epochs), then round(40/40) = 1, round(40/60) = 1
    assert [r["reward_epochs"] for r in rounds[:3]] == [4, 1, 1]


def test_trend_train_runs_the_recent_label_passes_of_carried_rounds(tmp_path):
    """reward.recent_labels/recent_epochs reach the process that trains: carried rounds log their
    recent passes on top of the capped ones, the first (fresh) round none."""
    rounds = _train_rounds(tmp_path, ["reward.recent_labels=20", "reward.recent_epochs=2"])
    assert [r["reward_recent_epochs"] for r in rounds[:3]] == [0, 2, 2]
    assert [r["reward_epochs"] for r in rounds[:3]] == [4, 2 + 1, 2 + 1]


def test_trend_train_pulls_towards_the_frozen_bc_policy_and_checks_r_hat_on_new_labels(tmp_path):
    """bc.frozen_prior_weight reaches the process that trains (its updates log the frozen pull beside
    the moving anchor's), and every round after the first logs r_hat's held-out agreement."""
    import json

    _train_rounds(tmp_path, ["bc.prior_weight=0.1", "bc.prior_anchor=averaged", "sac.actor_avg_tau=0.01",
                             "bc.frozen_prior_weight=0.02", "train.log_every=100"])
    rows = [json.loads(line) for line in (tmp_path / "run" / "metrics.jsonl").read_text().splitlines()]
    pulls = [r["frozen_prior_loss"] for r in rows if r["kind"] == "train" and "frozen_prior_loss" in r]
    assert pulls and all(p >= 0 for p in pulls) and max(pulls) > 0
    rounds = [r for r in rows if r["kind"] == "reward"]
    assert "reward_new_label_acc" not in rounds[0]
    assert all(0.0 <= r["reward_new_label_acc"] <= 1.0 and 0.0 <= r["reward_new_true_acc"] <= 1.0
               for r in rounds[1:]) and len(rounds) > 1
