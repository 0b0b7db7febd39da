"""reward.reinit_each_round: every round starts from fresh, seeded models; the warm-up restarts."""

import torch

from tests.segment_helpers import labelled_pairs
from trend_core.config import RewardConfig, SelectionConfig
from trend_core.reward import RewardEnsemble
from trend_core.reward_training import PreferenceDataset, RewardTrainer

OBS, ACT, H = 5, 2, 8


def _data(n: int = 64, seed: int = 0) -> PreferenceDataset:
    return labelled_pairs(n, OBS, ACT, H, seed)


def _trainer(reinit: bool, warmup: int = 0) -> RewardTrainer:
    cfg = RewardConfig(hidden=16, batch_size=16, epochs=2, reinit_each_round=reinit, early_stop_acc=1.0)
    sel = SelectionConfig(method="tri", keep_rate_warmup_epochs=warmup)
    ens = RewardEnsemble(OBS, ACT, 3, 16, 2, seed=0)
    return RewardTrainer(ens, cfg, sel, torch.device("cpu"), seed=0)


def _weights(t: RewardTrainer) -> list[torch.Tensor]:
    return [p.detach().clone() for p in t.ensemble.parameters()]


def test_each_round_starts_from_fresh_weights_and_the_same_seed_gives_the_same_models():
    data = _data()
    a, b = _trainer(True), _trainer(True)
    for t in (a, b):
        t.train_round(data)
        t.train_round(data)
    assert all(torch.equal(x, y) for x, y in zip(_weights(a), _weights(b), strict=True))
    carried = _trainer(False)
    carried.train_round(data)
    carried.train_round(data)
    assert not all(torch.equal(x, y) for x, y in zip(_weights(a), _weights(carried), strict=True))


def test_reinitialising_leaves_the_global_torch_rng_alone():
    t = _trainer(True)
    before = torch.get_rng_state()
    t.train_round(_data())
    assert torch.equal(before, torch.get_rng_state())


def test_the_keep_rate_warm_up_restarts_with_fresh_models():
    data = _data()
    fresh, carried = _trainer(True, warmup=2), _trainer(False, warmup=2)
    for t in (fresh, carried):
        t.train_round(data, epochs=2)
    # Second round, first epoch: fresh models keep every pair again, carried ones are past the ramp.
    assert fresh.train_round(data, epochs=1).selected_frac == 1.0
    assert carried.train_round(data, epochs=1).selected_frac < 0.7


def test_reinit_every_n_rounds_starts_fresh_only_on_rounds_one_plus_multiples_of_n():
    data = _data()
    cfg = RewardConfig(hidden=16, batch_size=16, epochs=2, reinit_every=3, early_stop_acc=1.0)
    t = RewardTrainer(RewardEnsemble(OBS, ACT, 3, 16, 2, seed=0), cfg,
                      SelectionConfig(method="tri", keep_rate_warmup_epochs=2), torch.device("cpu"), seed=0)
    fresh_rounds, kept = [], []
    for _ in range(7):
        before = _weights(t)
        stats = t.train_round(data, epochs=1)
        if t.fresh_round():
            fresh_rounds.append(t.rounds)
        kept.append(stats.selected_frac)
        after_first = _weights(t)
        assert not all(torch.equal(x, y) for x, y in zip(before, after_first, strict=True))
    assert fresh_rounds == [4, 7]
    # the keep-rate warm-up restarts on the fresh rounds only: every pair kept there, not on round 3
    assert kept[3] == 1.0 and kept[6] == 1.0
    assert kept[2] < 0.7


def test_reinit_every_one_is_reinit_each_round():
    data = _data()
    a = _trainer(True)
    cfg = RewardConfig(hidden=16, batch_size=16, epochs=2, reinit_every=1, early_stop_acc=1.0)
    b = RewardTrainer(RewardEnsemble(OBS, ACT, 3, 16, 2, seed=0), cfg, SelectionConfig(method="tri"),
                      torch.device("cpu"), seed=0)
    for t in (a, b):
        t.train_round(data)
        t.train_round(data)
    assert all(torch.equal(x, y) for x, y in zip(_weights(a), _weights(b), strict=True))


def test_rewarm_each_round_restarts_the_keep_rate_warm_up_for_carried_models():
    data = _data()
    cfg = RewardConfig(hidden=16, batch_size=16, epochs=2, rewarm_each_round=True, early_stop_acc=1.0)
    t = RewardTrainer(RewardEnsemble(OBS, ACT, 3, 16, 2, seed=0), cfg,
                      SelectionConfig(method="tri", keep_rate_warmup_epochs=2), torch.device("cpu"), seed=0)
    t.train_round(data, epochs=3)
    before = _weights(t)
    # Second round: every pair kept in its first epoch again, yet the models are carried, not fresh.
    assert t.train_round(data, epochs=1).selected_frac == 1.0
    assert not t.fresh_round()
    fresh = _trainer(True, warmup=2)
    fresh.train_round(data, epochs=3)
    fresh.train_round(data, epochs=1)
    assert not all(torch.equal(x, y) for x, y in zip(_weights(t), _weights(fresh), strict=True))
    assert not all(torch.equal(x, y) for x, y in zip(_weights(t), before, strict=True))
