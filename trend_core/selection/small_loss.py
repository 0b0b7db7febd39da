"""Small-loss selection: tri-teaching (the paper's eqs. 3-5) and self-teaching (its ablation).

    D_{k<-j} = the ceil(gamma*N) pairs with the smallest loss under peer j,
    (k, j) in {(2,1), (3,2), (1,3)}   (1-indexed; 0-indexed: peer(k) = (k - 1) mod K)

and model k steps on D_{k<-j} only; self-teaching gives model k its own small-loss pairs. The
options beyond the paper (selection.keep_rate_warmup_epochs, keep_rate_auto, keep_threshold, holdout, agree,
flip_confident) are compared in bench/denoise.py.
"""

from __future__ import annotations

import math

import torch

from trend_core.selection import (
    Selection,
    Stateless,
    estimate_noise_rate,
    peer_of,
    register,
    small_loss_mask,
    third_of,
    warmup_ramp,
)


class SmallLoss(Stateless):
    """Shared by self and tri: the keep-rate and the small-loss masks."""

    def keep_rate(self, epoch: int, probs: torch.Tensor | None = None, y: torch.Tensor | None = None) -> float:
        """Selection rate for this epoch: gamma, optionally estimated, ramped from 1 (co-teaching)."""
        gamma = self.cfg.keep_rate
        if self.cfg.keep_rate_auto and probs is not None and y is not None:
            gamma = max(self.cfg.keep_rate_min, 1.0 - estimate_noise_rate(probs, y))
        if self.cfg.keep_rate_warmup_epochs > 0:  # (not 1 - 1 * (1 - gamma): that can round across a ceil)
            gamma = 1.0 - warmup_ramp(epoch, self.cfg.keep_rate_warmup_epochs) * (1.0 - gamma)
        return gamma

    def small(self, losses: torch.Tensor, probs: torch.Tensor, y: torch.Tensor, epoch: int) -> torch.Tensor:
        """small[j]: the pairs model j ranks small-loss."""
        if self.cfg.keep_threshold is not None and epoch >= self.cfg.keep_rate_warmup_epochs:
            # Keep what the model does not confidently contradict: loss < -ln(p_min).
            return losses < -math.log(self.cfg.keep_threshold)
        return small_loss_mask(losses, self.keep_rate(epoch, probs, y))


@register("self")
class SelfTeaching(SmallLoss):
    def inputs_for(self, k: int, num_models: int) -> set[int]:
        return set(range(num_models)) if self.cfg.keep_rate_auto else {k}

    def select(self, losses: torch.Tensor, probs: torch.Tensor, y: torch.Tensor, epoch: int,
               fold: torch.Tensor | None = None) -> Selection:
        target = y.unsqueeze(0).expand(losses.shape[0], -1).clone()
        return Selection(self.small(losses, probs, y, epoch), target)


@register("tri")
class TriTeaching(SmallLoss):
    def reads_own_outputs(self) -> bool:
        # model k's mask comes from its peer's (and with agree, the third model's) losses; only the
        # estimated keep-rate averages over every model, k included
        return self.cfg.keep_rate_auto

    def inputs_for(self, k: int, num_models: int) -> set[int]:
        c = self.cfg
        if c.agree or c.flip_confident or c.keep_rate_auto or c.holdout:
            return set(range(num_models))
        return {k, peer_of(k, num_models)}

    def select(self, losses: torch.Tensor, probs: torch.Tensor, y: torch.Tensor, epoch: int,
               fold: torch.Tensor | None = None) -> Selection:
        k_models = losses.shape[0]
        if self.cfg.holdout and fold is not None and k_models >= 2:
            return self._holdout(losses, y, epoch, fold)
        target = y.unsqueeze(0).expand(k_models, -1).clone()
        small = self.small(losses, probs, y, epoch)
        # model k trains on the pairs its peer j ranks small-loss
        mask = small[[peer_of(k, k_models) for k in range(k_models)]].clone()
        if self.cfg.agree and k_models >= 3:
            mask &= small[[third_of(k, k_models) for k in range(k_models)]]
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
        """Held-out judges: pair i is only ever trained on by the models other than fold(i), and
        judged by model fold(i), which has never fitted its label — so its loss is not lowered by
        memorising a noisy label."""
        k_models, n = losses.shape
        judge_loss = losses.gather(0, fold.view(1, -1)).squeeze(0)  # (N,)
        target = y.unsqueeze(0).expand(k_models, -1).clone()
        mask = torch.zeros(k_models, n, dtype=torch.bool, device=losses.device)
        rate = self.keep_rate(epoch)
        for k in range(k_models):
            cand = fold != k
            if not cand.any():
                continue
            if self.cfg.keep_threshold is not None and epoch >= self.cfg.keep_rate_warmup_epochs:
                keep = cand & (judge_loss < -math.log(self.cfg.keep_threshold))
            else:
                sub = torch.nonzero(cand).flatten()
                keep_sub = small_loss_mask(judge_loss[sub], rate)
                keep = torch.zeros(n, dtype=torch.bool, device=losses.device)
                keep[sub[keep_sub]] = True
            mask[k] = keep
        return Selection(mask, target)
