"""reward.recent_labels / recent_epochs: a carried round first revisits only the newest labels, then
trains its (capped) passes over all of them; fresh models train as before."""

import numpy as np
import pytest
import torch

from tests.segment_helpers import labelled_pairs
from trend_core.config import RewardConfig, SelectionConfig, TrendConfig
from trend_core.reward import RewardEnsemble
from trend_core.reward_training import PreferenceDataset, RewardTrainer

OBS, ACT, H = 5, 2, 8


def _trainer(**reward) -> RewardTrainer:
    cfg = RewardConfig(hidden=32, batch_size=16, epochs=6, early_stop_acc=1.0, **reward)
    ens = RewardEnsemble(OBS, ACT, 3, 32, 2, seed=0)
    return RewardTrainer(ens, cfg, SelectionConfig(method="tri"), torch.device("cpu"), seed=0)


def _shifted(n_old: int, n_new: int, seed: int = 0) -> PreferenceDataset:
    """n_old pairs preferring a larger sum of feature 0, then n_new from elsewhere (feature 1 offset
    by +3) preferring a larger sum of feature 2: the newest labels teach what the old ones do not."""
    rng = np.random.default_rng(seed)
    d = PreferenceDataset(OBS, ACT, H, n_old + n_new)
    obs = rng.normal(size=(n_old + n_new, 2, H, OBS)).astype(np.float32)
    obs[n_old:, :, :, 1] += 3.0
    act = rng.uniform(-1, 1, (n_old + n_new, 2, H, ACT)).astype(np.float32)
    feat = np.where(np.arange(n_old + n_new) < n_old, 0, 2)[:, None, None]
    s = np.take_along_axis(obs, feat[..., None].repeat(2, 1).repeat(H, 2), axis=3)[..., 0].sum(-1)
    y = (s[:, 1] > s[:, 0]).astype(np.float32)
    d.add(obs, act, y, y)
    return d


def test_a_carried_round_adds_its_recent_passes_and_the_first_round_none():
    t = _trainer(max_round_pairs=40, recent_labels=10, recent_epochs=3)
    first = t.train_round(labelled_pairs(40, OBS, ACT, H))
    assert (first.recent_epochs, first.epochs) == (0, 6)  # fresh models: every label, every epoch
    later = t.train_round(labelled_pairs(40, OBS, ACT, H))
    assert (later.recent_epochs, later.epochs) == (3, 3 + 1)  # 3 over the newest 10, then 40/40 = 1
    assert len(later.epoch_clean_ratio) == 4
    assert t.epochs_done == 6 + 4


def test_fresh_rounds_skip_the_recent_passes():
    t = _trainer(reinit_every=2, recent_labels=10, recent_epochs=3)
    data = labelled_pairs(40, OBS, ACT, H)
    assert [t.train_round(data).recent_epochs for _ in range(4)] == [0, 3, 0, 3]


def test_a_pass_from_start_touches_only_the_pairs_from_start_on():
    t = _trainer()
    data = labelled_pairs(40, OBS, ACT, H)
    t._grow_cache(len(data))
    t.train_epoch(data, epoch=10, start=30)
    seen = t._seen[:, :40]
    assert seen[:, 30:].all() and not seen[:, :30].any()


def test_recent_passes_fit_the_newest_labels_that_carried_models_would_lag():
    data = _shifted(200, 40)
    old = _shifted(200, 0)
    accs = {}
    for recent in (0, 40):
        t = _trainer(max_round_pairs=240, recent_labels=recent, recent_epochs=20 if recent else 0)
        t.train_round(old)  # carried models that learned the old rule
        t.train_round(data)  # one pass over all 240, with or without 20 first over the newest 40
        new = slice(200, 240)
        accs[recent] = t.accuracy(data.obs[new], data.act[new], data.y[new])
    assert accs[40] > accs[0] + 0.1, accs


def test_recent_labels_and_epochs_come_together():
    with pytest.raises(ValueError, match="recent_labels and reward.recent_epochs"):
        RewardConfig(recent_labels=100)
    with pytest.raises(ValueError, match="recent_labels"):
        TrendConfig.model_validate({"reward": {"recent_epochs": 2}})
