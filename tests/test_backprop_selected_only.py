"""reward.backprop_selected_only: tri-teaching picks model k's pairs from its peers' losses alone, so
the trainer may select first and backpropagate through the selected pairs only. For the same
selection that is the same gradient; it only changes which peer predictions the selection reads
(the cache before this step's forward instead of after it)."""

import json

import numpy as np
import pytest
import torch

from tests.train_helpers import write_tiny_train_config
from trend_core.config import RewardConfig, SelectionConfig, load_config
from trend_core.reward import RewardEnsemble
from trend_core.reward_training import PreferenceDataset, RewardTrainer

OBS, ACT, H, K = 5, 2, 8, 3


def _data(n: int = 200, eps: float = 0.3, demo_every: int = 0) -> PreferenceDataset:
    """Pairs whose true preference is the larger sum of obs @ w, labels flipped with probability eps;
    every demo_every-th pair a trusted demo pair (labelled as the truth)."""
    rng = np.random.default_rng(0)
    obs = rng.normal(size=(n, 2, H, OBS)).astype(np.float32)
    act = rng.uniform(-1, 1, (n, 2, H, ACT)).astype(np.float32)
    w = rng.normal(size=OBS).astype(np.float32)
    truth = ((obs[:, 1] @ w).sum(1) > (obs[:, 0] @ w).sum(1)).astype(np.float32)
    y = np.where(rng.random(n) < eps, 1 - truth, truth).astype(np.float32)
    demo = np.zeros(n, bool)
    if demo_every:
        demo[::demo_every] = True
        y[demo] = truth[demo]
    d = PreferenceDataset(OBS, ACT, H, n)
    d.add(obs, act, y, truth, demo)
    return d


def _train(data: PreferenceDataset, selected_only: bool, peer_losses: str = "cached", epochs: int = 3,
           compile: bool = False, **selection) -> tuple[RewardTrainer, object]:
    rc = RewardConfig(hidden=32, layers=2, batch_size=32, epochs=epochs, early_stop_acc=1.0, lr=1e-3,
                      segment_length=H, compile=compile, backprop_selected_only=selected_only)
    tr = RewardTrainer(RewardEnsemble(OBS, ACT, K, 32, 2, seed=0), rc,
                       SelectionConfig(method="tri", peer_losses=peer_losses, **selection), torch.device("cpu"), seed=0)
    return tr, tr.train_round(data)


def _max_param_diff(a: RewardTrainer, b: RewardTrainer) -> float:
    pairs = zip(a.ensemble.parameters(), b.ensemble.parameters(), strict=True)
    return max((p - q).abs().max().item() for p, q in pairs)


@pytest.mark.parametrize("demo_every", [0, 5])
def test_with_fresh_peer_losses_it_trains_the_same_models_as_the_full_backward(demo_every):
    # Fresh peer losses are computed from the current weights in both paths: the selections are the
    # same, so only the row grouping of the matmuls differs. Demo pairs make the models keep
    # different numbers of pairs per minibatch (the padded columns must add nothing).
    data = _data(demo_every=demo_every)
    full, s_full = _train(data, False, "fresh")
    sel, s_sel = _train(data, True, "fresh")
    assert _max_param_diff(full, sel) < 1e-5
    assert s_sel.epoch_clean_ratio == pytest.approx(s_full.epoch_clean_ratio, abs=1e-12)
    assert (s_sel.train_acc, s_sel.selected_frac) == pytest.approx((s_full.train_acc, s_full.selected_frac))
    assert s_sel.loss == pytest.approx(s_full.loss, rel=1e-5)


def test_with_cached_peer_losses_it_is_deterministic_and_denoises_as_well_as_the_full_backward():
    data = _data(n=400)
    full, s_full = _train(data, False, epochs=8)
    a, s_a = _train(data, True, epochs=8)
    b, _ = _train(data, True, epochs=8)
    assert _max_param_diff(a, b) == 0.0  # same seed, same bits
    assert _max_param_diff(full, a) > 0  # the cache is read before this step's forward: other bits
    # what the selection is for: cleaner labels than the data's 70%, about as clean as before
    assert s_a.clean_ratio > 0.75
    assert abs(s_a.clean_ratio - s_full.clean_ratio) < 0.03
    truth = data.y_true[:len(data)]
    acc_full = full.accuracy(data.obs[:len(data)], data.act[:len(data)], truth)
    acc_sel = a.accuracy(data.obs[:len(data)], data.act[:len(data)], truth)
    assert acc_sel > 0.75 and abs(acc_sel - acc_full) < 0.05


def test_the_compiled_forward_gives_the_eager_path_s_selection():
    data = _data()
    eager, s_eager = _train(data, True, epochs=2)
    comp, s_comp = _train(data, True, epochs=2, compile=True)
    if comp._forward_each.state != "compiled":
        pytest.skip("torch.compile unavailable here")
    assert _max_param_diff(eager, comp) < 1e-5
    assert s_comp.epoch_clean_ratio == pytest.approx(s_eager.epoch_clean_ratio, abs=1e-12)


@pytest.mark.parametrize("selection", [{"method": "none"}, {"method": "rime"}, {"method": "self"},
                                       {"method": "tri", "keep_rate_auto": True}])
def test_a_selector_that_reads_the_model_s_own_outputs_is_refused_naming_the_key(selection):
    with pytest.raises(ValueError, match="reward.backprop_selected_only"):
        load_config(None, environ={}, overrides={"reward": {"backprop_selected_only": True}, "selection": selection})
    with pytest.raises(ValueError, match="reward.backprop_selected_only"):
        RewardTrainer(RewardEnsemble(OBS, ACT, K, 8, 1, seed=0), RewardConfig(backprop_selected_only=True),
                      SelectionConfig(**selection), torch.device("cpu"))


def test_tri_teaching_variants_that_only_read_the_peers_are_accepted():
    for selection in ({"method": "tri"}, {"method": "tri", "agree": True}, {"method": "tri", "holdout": True},
                      {"method": "tri", "flip_confident": 0.9}):
        cfg = load_config(None, environ={}, overrides={"reward": {"backprop_selected_only": True},
                                                       "selection": selection})
        assert cfg.reward.backprop_selected_only
        _, stats = _train(_data(n=64), True, epochs=1, **{k: v for k, v in selection.items() if k != "method"})
        assert stats.epochs == 1 and 0 < stats.selected_frac <= 1


def test_the_round_records_how_many_slots_it_forwarded_with_gradients():
    _, full = _train(_data(n=96), False, epochs=2)
    _, sel = _train(_data(n=96), True, epochs=2)
    assert full.grad_frac == 1.0
    # K x m slots per step, m the most pairs any model kept: at least what was kept, short of all
    assert sel.selected_frac <= sel.grad_frac < 1.0


@pytest.mark.parametrize("selected_only", [False, True], ids=["default", "selected_only"])
def test_trend_train_with_the_key_set_trains_its_rounds_through_the_selected_pairs_only(tmp_path, capsys,
                                                                                        selected_only):
    """The key on the command line reaches the learner's rounds: their metrics say how much of each
    step's forward carried gradients."""
    from services.cli import main
    from trend_core.runfolder import RunFolder

    cfg = write_tiny_train_config(tmp_path / "tiny.toml", query={"per_round": 40})
    run = tmp_path / "run"
    args = ["train", "-c", str(cfg), "--run-dir", str(run), "--steps", "300", "--no-progress"]
    if selected_only:
        args += ["--set", "reward.backprop_selected_only=true"]
    assert main(args) == 0
    capsys.readouterr()
    rounds = RunFolder(run).read_metrics("reward")
    assert len(rounds) >= 2
    assert json.loads((run / "config.json").read_text())["reward"]["backprop_selected_only"] is selected_only
    for r in rounds:
        if selected_only:
            assert r["selected_frac"] <= r["reward_grad_frac"] < 1.0
        else:
            assert r["reward_grad_frac"] == 1.0
