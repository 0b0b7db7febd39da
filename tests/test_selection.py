"""Tri-teaching and the baseline selectors pick exactly the pairs the paper says."""

import math

import pytest
import torch

from trend_core.config import RimeConfig, SelectionConfig
from trend_core.selection import make_selector, peer_of, small_loss_mask


def _losses(n: int = 10, k: int = 3, seed: int = 0) -> torch.Tensor:
    g = torch.Generator().manual_seed(seed)
    return torch.rand(k, n, generator=g)


def _select(name: str, losses: torch.Tensor, **kw):
    sel = make_selector(SelectionConfig(method=name, **kw))
    y = torch.zeros(losses.shape[1])
    probs = torch.full_like(losses, 0.5)
    return sel.select(losses, probs, y, epoch=0)


def test_peer_map_is_the_papers_cycle():
    # Paper, 1-indexed: (k, j) in {(2,1), (3,2), (1,3)}.
    assert {(k + 1, peer_of(k, 3) + 1) for k in range(3)} == {(2, 1), (3, 2), (1, 3)}


@pytest.mark.parametrize("k,j", [(2, 1), (3, 2), (1, 3)])
def test_tri_gives_model_k_the_gamma_smallest_loss_pairs_of_peer_j(k, j):
    losses = _losses(n=10)
    out = _select("tri", losses, keep_rate=0.6)
    chosen = set(torch.nonzero(out.mask[k - 1]).flatten().tolist())
    expected = set(torch.argsort(losses[j - 1])[:6].tolist())  # ceil(0.6 * 10) = 6
    assert chosen == expected
    assert len(chosen) == math.ceil(0.6 * 10)


def test_tri_rounds_the_kept_count_up():
    out = _select("tri", _losses(n=7), keep_rate=0.6)
    assert out.mask.sum(1).tolist() == [5, 5, 5]  # ceil(4.2)


def test_self_teaching_uses_each_models_own_losses():
    losses = _losses(n=10, seed=3)
    out = _select("self", losses, keep_rate=0.5)
    for k in range(3):
        assert set(torch.nonzero(out.mask[k]).flatten().tolist()) == set(torch.argsort(losses[k])[:5].tolist())


def test_none_trains_every_model_on_every_pair():
    out = _select("none", _losses())
    assert out.mask.all()


def test_small_loss_mask_breaks_ties_by_index():
    m = small_loss_mask(torch.tensor([[1.0, 0.0, 0.0, 0.0]]), 0.5)
    assert m.tolist() == [[False, True, True, False]]


def test_warmup_ramps_the_keep_rate_from_one_to_gamma():
    sel = make_selector(SelectionConfig(method="tri", keep_rate=0.6, keep_rate_warmup_epochs=4))
    assert [round(sel.keep_rate(e), 3) for e in (0, 2, 4, 8)] == [1.0, 0.8, 0.6, 0.6]


def test_flip_confident_flips_pairs_that_both_other_models_reject():
    losses = torch.zeros(3, 4)
    y = torch.tensor([1.0, 1.0, 0.0, 0.5])
    # P(sigma_1 preferred) per model: pair 0 every model says sigma_0 surely -> contrary to y=1.
    probs = torch.tensor([[0.02, 0.9, 0.5, 0.5]] * 3)
    sel = make_selector(SelectionConfig(method="tri", keep_rate=0.5, flip_confident=0.9))
    out = sel.select(losses, probs, y, 0)
    assert out.target[:, 0].tolist() == [0.0, 0.0, 0.0]  # flipped, and trained on
    assert out.mask[:, 0].all()
    assert out.target[:, 1:].tolist() == [[1.0, 0.0, 0.5]] * 3  # untouched


def test_rime_trusts_low_kl_pairs_and_flips_absurd_ones():
    y = torch.tensor([1.0, 1.0, 1.0])
    # ensemble-mean P(sigma_1): agrees (KL small), uncertain, and contradicts at p=1e-4 (KL 9.2).
    probs = torch.tensor([[0.95, 0.5, 1e-4]] * 3)
    sel = make_selector(SelectionConfig(method="rime", rime=RimeConfig(beta_max=0.0, beta_min=0.0)))
    out = sel.select(torch.zeros(3, 3), probs, y, 0)
    # tau_lower = -ln(ln 2) + 0.5 ln 2 = 0.713: pair 0 (KL 0.05) trusted, pair 1 (KL 0.693) trusted,
    # pair 2 (KL 9.2 > -ln 1e-3 = 6.9) flipped and kept.
    assert out.mask[0].tolist() == [True, True, True]
    assert out.target[0].tolist() == [1.0, 1.0, 0.0]
    probs2 = torch.tensor([[0.95, 0.3, 0.5]] * 3)  # KL 1.20 > 0.713 with beta 0: not trusted
    out2 = make_selector(SelectionConfig(method="rime", rime=RimeConfig(beta_max=0.0, beta_min=0.0))).select(
        torch.zeros(3, 3), probs2, y, 0)
    assert out2.mask[0].tolist() == [True, False, True]
