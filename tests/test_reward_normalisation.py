"""sac.reward_normalize = "std": SAC sees r_hat rescaled to unit std over replay; the ranking is kept."""

import numpy as np
import pytest

from tests.segment_helpers import random_label_round, random_segment
from trend_core.config import load_config
from trend_core.learner import TrendLearner
from trend_core.segments import Segment

OBS, ACT, H = 6, 2, 10


def _learner(normalize: str, pessimism: float = 0.0) -> TrendLearner:
    cfg = load_config(environ={}, overrides={
        "reward": {"hidden": 16, "segment_length": H, "epochs": 2}, "query": {"per_round": 8, "budget": 64},
        "sac": {"hidden": 16, "batch_size": 8, "seed_steps": 0, "reward_normalize": normalize,
                "reward_pessimism": pessimism},
        "bc": {"enabled": False},
        "train": {"device": "cpu"}})
    return TrendLearner(cfg, OBS, ACT)


def _segment(rng: np.random.Generator, episode: int) -> Segment:
    return random_segment(rng, episode, H, OBS, ACT)


def _one_round(lrn: TrendLearner, rng: np.random.Generator) -> None:
    random_label_round(lrn, rng, H, OBS, ACT)


def test_std_normalisation_gives_sac_unit_std_rewards_with_the_same_ranking():
    rng = np.random.default_rng(0)
    lrn = _learner("std")
    _one_round(lrn, rng)
    n = len(lrn.replay)
    r = lrn.replay.reward[:n]
    assert abs(r.mean()) < 1e-4 and r.std() == pytest.approx(1.0, rel=1e-3)
    raw = lrn.reward_of(lrn.replay.obs[:n], lrn.replay.act[:n])
    shift, scale = lrn.reward_norm
    assert scale == pytest.approx(raw.std(), rel=1e-4) and shift == pytest.approx(raw.mean(), abs=1e-5)
    np.testing.assert_allclose(r, (raw - shift) / scale, rtol=1e-4, atol=1e-5)
    assert np.array_equal(np.argsort(r), np.argsort(raw))


def test_new_transitions_get_the_current_normalisation_and_it_survives_a_checkpoint():
    rng = np.random.default_rng(1)
    lrn = _learner("std")
    _one_round(lrn, rng)
    seg = _segment(rng, 99)
    before = len(lrn.replay)
    lrn.add_segment(seg)
    shift, scale = lrn.reward_norm
    expected = (lrn.reward_of(seg.obs[:-1], seg.actions) - shift) / scale
    np.testing.assert_allclose(lrn.replay.reward[before:before + H], expected, rtol=1e-5, atol=1e-6)
    back = _learner("std")
    back.load_state_dict(lrn.state_dict())
    assert back.reward_norm == lrn.reward_norm != (0.0, 1.0)


def test_without_normalisation_sac_sees_r_hat_itself():
    rng = np.random.default_rng(2)
    lrn = _learner("none")
    _one_round(lrn, rng)
    n = len(lrn.replay)
    assert lrn.reward_norm == (0.0, 1.0)
    np.testing.assert_allclose(lrn.replay.reward[:n], lrn.reward_of(lrn.replay.obs[:n], lrn.replay.act[:n]),
                               rtol=1e-6)


def _truth_learner(seed: int) -> TrendLearner:
    """A learner whose pool holds 30 segments with true reward obs[:, 0]."""
    rng = np.random.default_rng(seed)
    lrn = _learner("none")
    for e in range(30):
        seg = _segment(rng, e)
        seg.rewards = seg.obs[:-1, 0].copy()
        lrn.add_segment(seg)
    return lrn


def _truth_queries(lrn: TrendLearner) -> tuple[list, np.ndarray]:
    """A round's queries and the labels their true returns give (1: the second segment's is higher)."""
    queries = lrn.make_queries()
    r0 = np.array([lrn.pool.get(q.seg0).true_return for q in queries])
    r1 = np.array([lrn.pool.get(q.seg1).true_return for q in queries])
    return queries, (r1 > r0).astype(float)


def _train_on_truth(flip: bool) -> dict[str, float]:
    """Segments whose true reward is obs[:, 0]; labels from the true returns (or always reversed)."""
    lrn = _truth_learner(3)
    for _ in range(6):
        queries, y = _truth_queries(lrn)
        lrn.add_labels({q.query_id: float(1 - v if flip else v) for q, v in zip(queries, y, strict=True)})
        lrn.reward_trainer.train_round(lrn.prefs, epochs=10, early_stop_acc=1.0)
        lrn.reward_rounds += 1
    return lrn.reward_quality()


def test_reward_quality_measures_ranking_against_the_true_returns():
    good, bad = _train_on_truth(flip=False), _train_on_truth(flip=True)
    assert good["reward_true_pair_acc"] > 0.65 and good["reward_true_corr"] > 0.5
    assert bad["reward_true_pair_acc"] < 0.35 and bad["reward_true_corr"] < -0.5
    assert good["reward_std"] > 0


def test_a_pessimistic_reward_is_the_members_mean_less_beta_spreads_and_off_it_is_the_mean():
    import torch

    plain, pess = _learner("none"), _learner("none", pessimism=2.0)
    _one_round(plain, np.random.default_rng(4))
    _one_round(pess, np.random.default_rng(4))
    n = len(pess.replay)
    obs, act = pess.replay.obs[:n], pess.replay.act[:n]
    with torch.no_grad():
        members = torch.stack([m(torch.as_tensor(obs), torch.as_tensor(act)) for m in pess.ensemble.members])
    # each member standardised over the replay buffer it relabels, then mean - beta * spread
    z = (members - members.mean(1, keepdim=True)) / members.std(1, unbiased=False, keepdim=True)
    expected = (z.mean(0) - 2.0 * z.std(0)).numpy()
    np.testing.assert_allclose(pess.replay.reward[:n], expected, rtol=1e-4, atol=1e-5)
    assert (pess.replay.reward[:n] < z.mean(0).numpy()).all()  # the members never agree exactly
    # Off (the default), SAC's reward is the ensemble mean itself, bit for bit.
    m = len(plain.replay)
    assert np.array_equal(plain.replay.reward[:m], plain.reward_of(plain.replay.obs[:m], plain.replay.act[:m]))


def test_pessimism_ignores_an_offset_and_a_scale_of_one_member():
    """A Bradley-Terry member shifted and scaled ranks every pair as before: the spread that the
    pessimistic reward subtracts must not change with it (and without standardising it does)."""
    import torch

    from trend_core.reward import pessimistic

    r = torch.randn(3, 500, generator=torch.Generator().manual_seed(0))
    moved = r.clone()
    moved[1] = 3.0 * r[1] + 0.5

    def stats(x: torch.Tensor) -> torch.Tensor:
        return torch.stack([x.mean(1), x.std(1, unbiased=False)])

    torch.testing.assert_close(pessimistic(moved, 1.0, stats(moved)), pessimistic(r, 1.0, stats(r)),
                               rtol=1e-4, atol=1e-5)
    assert (pessimistic(moved, 1.0) - pessimistic(r, 1.0)).abs().max() > 0.5


def _rounds_on_truth(flip_last: bool) -> dict[str, float]:
    """Rounds of labels from the true returns (true reward obs[:, 0]); the last round's given labels
    reversed where ``flip_last`` (a teacher gone wrong), its truths kept. Returns that round's record."""
    lrn = _truth_learner(5)
    lrn.cfg.reward.epochs = 10
    for r in range(6):
        queries, y = _truth_queries(lrn)
        if flip_last and r == 5:
            y = 1 - y
        lrn.add_labels({q.query_id: float(v) for q, v in zip(queries, y, strict=True)})
        record = lrn.round_record(lrn.train_reward())
        if r == 0:
            assert "reward_new_label_acc" not in record  # no r_hat before the first round to hold out
        else:  # each round holds out exactly the labels that came in since the last one
            assert lrn.labels_trained == len(lrn.prefs) == 8 * (r + 1)
    return record


def test_r_hat_is_checked_on_each_rounds_new_labels_before_it_trains_on_them():
    agree, flipped = _rounds_on_truth(flip_last=False), _rounds_on_truth(flip_last=True)
    assert agree["reward_new_label_acc"] == agree["reward_new_true_acc"] >= 0.75
    # The same r_hat and pairs: the reversed labels read as disagreement, the truth does not move.
    assert flipped["reward_new_true_acc"] == agree["reward_new_true_acc"]
    assert flipped["reward_new_label_acc"] == pytest.approx(1 - agree["reward_new_label_acc"])


def test_the_held_out_label_count_survives_a_checkpoint():
    rng = np.random.default_rng(6)
    lrn = _learner("none")
    _one_round(lrn, rng)
    state = lrn.state_dict()
    back = _learner("none")
    back.load_state_dict(state)
    assert back.labels_trained == lrn.labels_trained == len(lrn.prefs) > 0
    del state["counters"]["labels_trained"]  # a checkpoint from before the count
    old = _learner("none")
    old.load_state_dict(state)
    assert old.labels_trained == len(lrn.prefs)
