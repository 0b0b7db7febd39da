"""Which preference pairs each reward model trains on: tri-teaching and its baselines.

A selector sees, for one minibatch, every model's per-pair loss and prediction and returns a
keep-mask per model (and the target each model trains towards, which only changes when a
strategy flips labels). The paper's tri-teaching (eqs. 3-5):

    D_{k<-j} = the ceil(gamma*N) pairs with the smallest loss under peer j,
    (k, j) in {(2,1), (3,2), (1,3)}   (1-indexed; 0-indexed: peer(k) = (k - 1) mod K)

and model k steps on D_{k<-j} only.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch

from trend_core.config import RewardConfig


@dataclass
class Selection:
    mask: torch.Tensor  # (K, N) bool: model k trains on pair i
    target: torch.Tensor  # (K, N) float: y each model trains towards (flips applied)


def peer_of(k: int, num_models: int) -> int:
    """The model that picks model k's training pairs: 2<-1, 3<-2, 1<-3 in the paper's numbering."""
    return (k - 1) % num_models


def small_loss_mask(loss: torch.Tensor, rate: float) -> torch.Tensor:
    """Bool mask of the ceil(rate*N) entries with the smallest loss (ties broken by index)."""
    n = loss.shape[-1]
    keep = min(n, max(1, math.ceil(rate * n)))
    idx = torch.argsort(loss, dim=-1, stable=True)[..., :keep]
    mask = torch.zeros_like(loss, dtype=torch.bool)
    return mask.scatter_(-1, idx, True)


class Selector:
    """Stateless for tri/self/none; RIME keeps running KL statistics across calls."""

    def __init__(self, cfg: RewardConfig):
        self.cfg = cfg
        self.name = cfg.selector
        self.rounds = 0
        # RIME running statistics of trusted-sample KL (max and variance), updated by EMA.
        self._kl_max = math.log(2.0)
        self._kl_var = 1.0

    def start_round(self) -> None:
        self.rounds += 1

    def inputs_for(self, k: int, num_models: int) -> set[int]:
        """Which models' outputs the selection for model k looks at (saves forward passes)."""
        if self.name == "none":
            return {k}
        if self.name == "self" and not self.cfg.gamma_auto:
            return {k}
        if self.name == "tri" and not (self.cfg.agree or self.cfg.flip_confident or self.cfg.gamma_auto
                                       or self.cfg.holdout):
            return {k, peer_of(k, num_models)}
        return set(range(num_models))

    def keep_rate(self, epoch: int, losses: torch.Tensor | None = None,
                  probs: torch.Tensor | None = None, y: torch.Tensor | None = None) -> float:
        """Selection rate for this epoch: gamma, optionally ramped (co-teaching) or estimated."""
        gamma = self.cfg.gamma
        if self.cfg.gamma_auto and probs is not None and y is not None:
            gamma = max(self.cfg.gamma_min, 1.0 - estimate_noise_rate(probs, y))
        if self.cfg.warmup_epochs > 0:
            ramp = min(1.0, epoch / self.cfg.warmup_epochs)
            gamma = 1.0 - ramp * (1.0 - gamma)
        return gamma

    def select(self, losses: torch.Tensor, probs: torch.Tensor, y: torch.Tensor, epoch: int,
               fold: torch.Tensor | None = None) -> Selection:
        """losses, probs: (K, N) per-model loss and P[sigma_1 > sigma_0]; y: (N,) labels;
        fold: (N,) fold of each pair (dataset index mod K), used by the ``holdout`` option."""
        k_models, _ = losses.shape
        if self.name == "tri" and self.cfg.holdout and fold is not None and k_models >= 2:
            return self._holdout(losses, y, epoch, fold)
        target = y.unsqueeze(0).expand(k_models, -1).clone()
        if self.name == "none":
            return Selection(torch.ones_like(losses, dtype=torch.bool), target)
        if self.name == "rime":
            return self._rime(probs, y, target)
        if self.cfg.keep_threshold is not None and epoch >= self.cfg.warmup_epochs:
            # Keep what the model does not confidently contradict: loss < -ln(p_min).
            small = losses < -math.log(self.cfg.keep_threshold)
        else:
            rate = self.keep_rate(epoch, losses, probs, y)
            small = small_loss_mask(losses, rate)  # small[j]: model j's own small-loss pairs
        if self.name == "self":
            return Selection(small, target)
        # tri: model k trains on the pairs its peer j ranks small-loss.
        peers = [peer_of(k, k_models) for k in range(k_models)]
        mask = small[peers].clone()
        if self.cfg.agree and k_models >= 3:
            thirds = [third_of(k, k_models) for k in range(k_models)]
            mask &= small[thirds]
        if self.cfg.flip_confident is not None and k_models >= 3:
            c = self.cfg.flip_confident
            p_label = probs * y + (1 - probs) * (1 - y)  # each model's P(the given label)
            for k in range(k_models):
                others = [i for i in range(k_models) if i != k]
                contrary = (p_label[others] < 1 - c).all(0) & (y != 0.5)
                target[k, contrary] = 1.0 - y[contrary]
                mask[k, contrary] = True
        return Selection(mask, target)

    def _holdout(self, losses: torch.Tensor, y: torch.Tensor, epoch: int, fold: torch.Tensor) -> Selection:
        """Tri-teaching with held-out judges: pair i is only ever trained on by the models other
        than fold(i), and judged by model fold(i), which has never fitted its label — so its loss
        is not lowered by memorising a noisy label."""
        k_models, n = losses.shape
        judge_loss = losses.gather(0, fold.view(1, -1)).squeeze(0)  # (N,)
        target = y.unsqueeze(0).expand(k_models, -1).clone()
        mask = torch.zeros(k_models, n, dtype=torch.bool, device=losses.device)
        rate = self.keep_rate(epoch)
        for k in range(k_models):
            cand = fold != k
            if not cand.any():
                continue
            if self.cfg.keep_threshold is not None and epoch >= self.cfg.warmup_epochs:
                keep = cand & (judge_loss < -math.log(self.cfg.keep_threshold))
            else:
                sub = torch.nonzero(cand).flatten()
                keep_sub = small_loss_mask(judge_loss[sub], rate)
                keep = torch.zeros(n, dtype=torch.bool, device=losses.device)
                keep[sub[keep_sub]] = True
            mask[k] = keep
        return Selection(mask, target)

    def _rime(self, probs: torch.Tensor, y: torch.Tensor, target: torch.Tensor) -> Selection:
        """RIME-style: trust pairs whose ensemble KL is below a dynamic bound, flip the absurd ones.

        tau_lower = -ln(rho) + alpha*rho + min(beta_t * var, 3), with rho the running max of
        trusted KL; beta_t decays linearly per reward round. Flip when KL > -ln(tau_flip).
        """
        cfg = self.cfg
        p = probs.mean(0).clamp(1e-6, 1 - 1e-6)
        kl = -(y * torch.log(p) + (1 - y) * torch.log(1 - p))
        beta = max(cfg.rime_beta_min, cfg.rime_beta_max
                   - (cfg.rime_beta_max - cfg.rime_beta_min) * self.rounds / cfg.rime_beta_decay_rounds)
        rho = max(self._kl_max, 1e-8)
        tau_lower = -math.log(rho) + cfg.rime_alpha * rho + min(beta * self._kl_var, 3.0)
        trusted = kl < tau_lower
        flip = (kl > -math.log(cfg.rime_flip_tau)) & (y != 0.5)
        if trusted.any():
            kt = kl[trusted]
            self._kl_max = 0.9 * self._kl_max + 0.1 * float(kt.max())
            self._kl_var = 0.9 * self._kl_var + 0.1 * (float(kt.var()) if kt.numel() > 1 else 0.0)
        target[:, flip] = 1.0 - y[flip]
        keep = (trusted | flip).unsqueeze(0).expand_as(target).clone()
        return Selection(keep, target)


def third_of(k: int, num_models: int) -> int:
    """For three models, the one that is neither k nor k's peer."""
    return (k + 1) % num_models


def estimate_noise_rate(probs: torch.Tensor, y: torch.Tensor) -> float:
    """Share of non-equal pairs whose label contradicts the ensemble's majority prediction."""
    decided = y != 0.5
    if not decided.any():
        return 0.0
    pred = (probs.mean(0) > 0.5).float()
    return float((pred[decided] != y[decided]).float().mean())
