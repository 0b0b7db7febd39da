"""The clean-label ratio a reward round reports: the share of trained-on targets that are right."""

import numpy as np
import pytest
import torch

from trend_core.config import RewardConfig, SelectionConfig
from trend_core.reward import RewardEnsemble
from trend_core.reward_training import PreferenceDataset, RewardTrainer

OBS, ACT, H = 4, 2, 10


def _noisy_data(n: int, eps: float, seed: int = 0) -> tuple[PreferenceDataset, float]:
    """Pairs whose true preference is the larger summed first feature; a share eps of labels flipped."""
    rng = np.random.default_rng(seed)
    obs = rng.normal(size=(n, 2, H, OBS)).astype(np.float32)
    act = rng.uniform(-1, 1, (n, 2, H, ACT)).astype(np.float32)
    y_true = (obs[:, 1, :, 0].sum(1) > obs[:, 0, :, 0].sum(1)).astype(np.float32)
    flip = rng.random(n) < eps
    y = np.where(flip, 1 - y_true, y_true).astype(np.float32)
    d = PreferenceDataset(OBS, ACT, H, n)
    d.add(obs, act, y, y_true)
    return d, float(1 - flip.mean())


def _trainer(selector: str, epochs: int, warmup: int = 0) -> RewardTrainer:
    cfg = RewardConfig(hidden=32, layers=2, batch_size=64, epochs=epochs, early_stop_acc=1.0, lr=1e-3)
    sel = SelectionConfig(method=selector, keep_rate_warmup_epochs=warmup)
    torch.manual_seed(0)
    return RewardTrainer(RewardEnsemble(OBS, ACT, 3, 32, 2, seed=0), cfg, sel, torch.device("cpu"), seed=0)


def test_training_on_every_pair_reports_the_datasets_own_clean_share():
    data, clean_share = _noisy_data(300, eps=0.4)
    stats = _trainer("none", epochs=3).train_round(data)
    assert stats.epoch_clean_ratio == pytest.approx([clean_share] * 3)
    assert stats.clean_ratio == pytest.approx(clean_share)


def test_tri_teaching_cleans_the_trained_on_labels_once_its_warm_up_is_over():
    data, clean_share = _noisy_data(600, eps=0.4)
    stats = _trainer("tri", epochs=12, warmup=3).train_round(data)
    # The first warm-up epoch keeps every pair, so it sees the dataset as it is ...
    assert stats.epoch_clean_ratio[0] == pytest.approx(clean_share)
    # ... the selection at gamma then keeps mostly right labels, and the round's figure is the
    # mean over all its epochs while the last epoch's is reported on its own.
    assert stats.clean_ratio_last_epoch == stats.epoch_clean_ratio[-1]
    assert stats.clean_ratio_last_epoch > clean_share + 0.15
    assert stats.clean_ratio == pytest.approx(np.mean(stats.epoch_clean_ratio))
    assert clean_share < stats.clean_ratio < stats.clean_ratio_last_epoch
