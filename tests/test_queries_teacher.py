"""Disagreement sampling and the scripted noisy teacher."""

import numpy as np
import pytest
import torch

from trend_core.config import TeacherConfig
from trend_core.queries import (
    SegmentPool,
    disagreement_scores,
    pair_disagreement,
    sample_queries,
    select_top,
    uniform_pairs,
)
from trend_core.reward import RewardEnsemble
from trend_core.segments import Segment
from trend_core.teacher import NO_PREFERENCE, ScriptedTeacher


def _segment(rng, episode, h=5, obs_dim=3):
    return Segment(obs=rng.standard_normal((h + 1, obs_dim)).astype(np.float32),
                   actions=rng.uniform(-1, 1, (h, 2)).astype(np.float32),
                   rewards=rng.random(h).astype(np.float32), successes=np.zeros(h, bool),
                   terminals=np.zeros(h, bool), episode=episode)


def _per_pair_scores(ens, pool, pairs):
    """The reference: disagreement_scores on both sides of every pair, stacked."""
    o0, a0 = pool.stack(pairs[:, 0])
    o1, a1 = pool.stack(pairs[:, 1])
    return disagreement_scores(ens, np.stack([o0, o1], 1), np.stack([a0, a1], 1), torch.device("cpu"))


def test_select_top_returns_highest_scores_first():
    assert select_top(np.array([0.1, 0.9, 0.5, 0.7]), 2).tolist() == [1, 3]


def test_disagreement_sampling_keeps_the_highest_std_candidates():
    rng = np.random.default_rng(0)
    pool = SegmentPool(max_episodes=100)
    for e in range(40):
        pool.add(_segment(rng, e))
    ens = RewardEnsemble(3, 2, k=3, hidden=16, layers=2, seed=1)
    cpu = torch.device("cpu")
    chosen = sample_queries(pool, 5, np.random.default_rng(42), ens, cpu, multiplier=10)
    # Re-draw the same 50 candidates and score them all.
    cand = uniform_pairs(pool.ids(), 50, np.random.default_rng(42))
    scores = _per_pair_scores(ens, pool, cand)
    best = cand[np.argsort(-scores)[:5]]
    assert chosen.tolist() == best.tolist()
    # and the std is the ensemble's std of P[sigma_1 > sigma_0]
    o0, a0 = pool.stack(cand[:, 0])
    o1, a1 = pool.stack(cand[:, 1])
    p = ens.preference_probs(torch.as_tensor(np.stack([o0, o1], 1)), torch.as_tensor(np.stack([a0, a1], 1)))
    np.testing.assert_allclose(scores, p.std(0, unbiased=False).numpy(), rtol=1e-5)


def test_pair_disagreement_scores_each_segment_once_with_the_same_result():
    rng = np.random.default_rng(3)
    pool = SegmentPool(max_episodes=100)
    for e in range(30):
        pool.add(_segment(rng, e))
    ens = RewardEnsemble(3, 2, k=3, hidden=16, layers=2, seed=2)
    cpu = torch.device("cpu")
    pairs = uniform_pairs(pool.ids(), 400, np.random.default_rng(5))  # many repeats of 30 segments
    ref = _per_pair_scores(ens, pool, pairs)
    got = pair_disagreement(ens, pool, pairs, cpu, chunk=7)  # chunks smaller than the segments
    assert got.shape == (400,)
    np.testing.assert_allclose(got, ref, rtol=1e-5, atol=1e-7)
    assert got.std() > 0  # the scores tell the pairs apart


def test_uniform_pairs_never_pair_a_segment_with_itself():
    pairs = uniform_pairs(np.arange(3), 1000, np.random.default_rng(0))
    assert (pairs[:, 0] != pairs[:, 1]).all()


def test_pool_keeps_only_the_last_episodes():
    rng = np.random.default_rng(0)
    pool = SegmentPool(max_episodes=3)
    for e in range(5):
        for _ in range(2):
            pool.add(_segment(rng, e))
    assert sorted({s.episode for s in pool.segments.values()}) == [2, 3, 4]
    assert len(pool) == 6


@pytest.mark.parametrize("eps", [0.2, 0.3, 0.4])
def test_teacher_flip_rate_lies_within_statistical_bounds(eps):
    rng = np.random.default_rng(1)
    n = 20_000
    r0, r1 = rng.random((n, 50)), rng.random((n, 50))
    lab = ScriptedTeacher(TeacherConfig(eps=eps, seed=3)).label(r0, r1)
    flipped = float((lab.y != lab.y_true).mean())
    sigma = np.sqrt(eps * (1 - eps) / n)
    assert abs(flipped - eps) < 4 * sigma
    assert (lab.y_true == (r1.sum(1) > r0.sum(1))).all()


def test_noise_free_teacher_prefers_the_larger_true_return():
    r0 = np.array([[1.0, 1.0], [0.0, 0.0], [1.0, 0.0]])
    r1 = np.array([[0.0, 0.0], [1.0, 1.0], [0.0, 1.0]])
    assert ScriptedTeacher(TeacherConfig(eps=0.0)).label(r0, r1).y.tolist() == [0.0, 1.0, 0.5]


def test_teacher_equal_and_skip_knobs():
    r0 = np.array([[1.0], [0.1], [5.0]])
    r1 = np.array([[1.05], [0.2], [1.0]])
    lab = ScriptedTeacher(TeacherConfig(eps=0.0, equal_threshold=0.1, skip_threshold=0.5)).label(r0, r1)
    assert lab.y.tolist() == [0.5, NO_PREFERENCE, 0.0]
