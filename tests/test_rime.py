"""RIME's selector and the trainer options its paper uses: statistics once per pass, fresh
statistics with fresh models, a warm-up that trusts everything, early stop on the targets trained
on, and a learning-rate warm-up with the labels received."""

import math

import pytest
import torch

from tests.test_clean_ratio import _noisy_data
from trend_core.config import RewardConfig, RimeConfig, SelectionConfig
from trend_core.reward import RewardEnsemble
from trend_core.reward_training import RewardTrainer
from trend_core.selection import make_selector
from trend_core.selection.rime import KL_MAX0, KL_VAR0


def _kl(p: float, y: float = 1.0) -> float:
    return -(y * math.log(p) + (1 - y) * math.log(1 - p))


def test_rime_updates_its_kl_statistics_once_per_pass_over_the_data():
    sel = make_selector(SelectionConfig(method="rime"))
    y = torch.ones(2)
    for p in (0.9, 0.6):  # two minibatches of one pass; every pair is trusted at the start
        sel.select(torch.zeros(3, 2), torch.full((3, 2), p), y, epoch=0)
    assert (sel.kl_max, sel.kl_var) == (KL_MAX0, KL_VAR0)  # nothing moves within the pass
    sel.end_epoch()
    kls = torch.tensor([_kl(0.9)] * 2 + [_kl(0.6)] * 2)
    assert sel.kl_max == pytest.approx(0.9 * KL_MAX0 + 0.1 * _kl(0.6))
    assert sel.kl_var == pytest.approx(0.9 * KL_VAR0 + 0.1 * float(kls.var()))


def test_rime_starts_its_statistics_over_with_fresh_models_and_keeps_them_otherwise():
    for fresh in (True, False):
        sel = make_selector(SelectionConfig(method="rime"))
        sel.kl_max, sel.kl_var = 0.05, 0.01  # what a previous round's trained models left
        sel.start_round(fresh_models=fresh)
        assert (sel.kl_max, sel.kl_var) == ((KL_MAX0, KL_VAR0) if fresh else (0.05, 0.01))


def test_rime_trusts_every_pair_and_flips_none_during_the_warm_up():
    sel = make_selector(SelectionConfig(method="rime", keep_rate_warmup_epochs=2,
                                         rime=RimeConfig(beta_max=0.0, beta_min=0.0)))
    y = torch.tensor([1.0, 1.0])
    probs = torch.tensor([[0.3, 1e-4]] * 3)  # one untrusted, one absurd pair (flipped after the warm-up)
    warm = sel.select(torch.zeros(3, 2), probs, y, epoch=1)
    assert warm.mask.all() and warm.target.tolist() == [[1.0, 1.0]] * 3
    after = sel.select(torch.zeros(3, 2), probs, y, epoch=2)
    assert after.mask[0].tolist() == [False, True] and after.target[0].tolist() == [1.0, 0.0]


def _trainer(method: str, **kw) -> RewardTrainer:
    cfg = RewardConfig(hidden=32, layers=2, batch_size=64, lr=1e-3, **kw)
    sel = SelectionConfig(method=method)
    return RewardTrainer(RewardEnsemble(4, 2, 3, 32, 2, seed=0), cfg, sel, torch.device("cpu"), seed=0)


def test_early_stop_on_selected_targets_stops_where_the_given_labels_never_let_it():
    data, _ = _noisy_data(400, eps=0.4)
    on_labels = _trainer(method="tri", epochs=15, early_stop_acc=0.85).train_round(data)
    on_selected = _trainer(method="tri", epochs=15, early_stop_acc=0.85, early_stop_on="selected").train_round(data)
    # 40% flipped labels cap accuracy against them near 0.55; the selected targets pass 0.85.
    assert on_labels.epochs == 15 and on_labels.train_acc < 0.85
    assert on_selected.epochs < 15


def test_reward_learning_rate_ramps_with_the_labels_received():
    data, _ = _noisy_data(100, eps=0.0)
    tr = _trainer(method="none", epochs=1, lr_warmup_labels=400)
    tr.train_round(data)
    assert [g["lr"] for g in tr.opt.param_groups] == pytest.approx([1e-3 * 100 / 400])
    plain = _trainer(method="none", epochs=1)
    plain.train_round(data)
    assert [g["lr"] for g in plain.opt.param_groups] == pytest.approx([1e-3])
