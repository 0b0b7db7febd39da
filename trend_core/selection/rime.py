"""RIME (Cheng et al. 2024), re-implemented from its paper: trust a pair when the ensemble's KL to
its label is small, flip it when the KL says the label is absurd.

    KL_i = -[y_i ln p_i + (1 - y_i) ln(1 - p_i)],   p_i the ensemble-mean P[sigma_1 > sigma_0]
    trusted:  KL_i < tau_lower = -ln(rho) + alpha * rho + min(beta_t * s, 3)
    flipped:  KL_i > -ln(tau_flip)

rho is the running max and s the running variance of the trusted pairs' KL (an EMA, updated once
per pass over the data), beta_t decays linearly per reward round from beta_max to beta_min.
With fresh models every round (reward.reinit_each_round) the statistics start over with them, and
during the keep-rate warm-up (selection.keep_rate_warmup_epochs) every pair is trusted and none flipped: models
that have learned nothing yet cannot tell a noisy label from a clean one.
"""

from __future__ import annotations

import math
from typing import Any

import torch

from trend_core.config import SelectionConfig
from trend_core.selection import Selection, keep_all, register

KL_MAX0, KL_VAR0 = math.log(2.0), 1.0  # an untrained ensemble says p = 0.5: KL = ln 2 for every pair


@register("rime")
class Rime:
    def __init__(self, cfg: SelectionConfig):
        self.cfg = cfg
        self.rounds = 0
        self.kl_max, self.kl_var = KL_MAX0, KL_VAR0
        self._epoch_kl: list[torch.Tensor] = []  # the trusted pairs' KL seen in this pass

    def start_round(self, fresh_models: bool) -> None:
        self.rounds += 1
        if fresh_models:
            self.kl_max, self.kl_var = KL_MAX0, KL_VAR0
        self._epoch_kl = []

    def end_epoch(self) -> None:
        if self._epoch_kl:
            kt = torch.cat(self._epoch_kl)
            self.kl_max = 0.9 * self.kl_max + 0.1 * float(kt.max())
            self.kl_var = 0.9 * self.kl_var + 0.1 * (float(kt.var()) if kt.numel() > 1 else 0.0)
        self._epoch_kl = []

    def reads_own_outputs(self) -> bool:
        return True  # the ensemble-mean KL includes model k

    def inputs_for(self, k: int, num_models: int) -> set[int]:
        return set(range(num_models))

    def beta(self) -> float:
        c = self.cfg.rime
        return max(c.beta_min, c.beta_max - (c.beta_max - c.beta_min) * self.rounds / c.beta_decay_rounds)

    def tau_lower(self) -> float:
        rho = max(self.kl_max, 1e-8)
        return -math.log(rho) + self.cfg.rime.alpha * rho + min(self.beta() * self.kl_var, 3.0)

    def select(self, losses: torch.Tensor, probs: torch.Tensor, y: torch.Tensor, epoch: int,
               fold: torch.Tensor | None = None) -> Selection:
        if epoch < self.cfg.keep_rate_warmup_epochs:
            return keep_all(losses, y)
        p = probs.mean(0).clamp(1e-6, 1 - 1e-6)
        kl = -(y * torch.log(p) + (1 - y) * torch.log(1 - p))
        trusted = kl < self.tau_lower()
        flip = (kl > -math.log(self.cfg.rime.flip_tau)) & (y != 0.5)
        if trusted.any():
            self._epoch_kl.append(kl[trusted].detach().float())
        target = y.unsqueeze(0).expand(losses.shape[0], -1).clone()
        target[:, flip] = 1.0 - y[flip]
        keep = (trusted | flip).unsqueeze(0).expand_as(target).clone()
        return Selection(keep, target)

    def state_dict(self) -> dict[str, Any]:
        return {"rounds": self.rounds, "kl_max": self.kl_max, "kl_var": self.kl_var}

    def load_state_dict(self, state: dict[str, Any]) -> None:
        self.rounds, self.kl_max, self.kl_var = state["rounds"], state["kl_max"], state["kl_var"]
