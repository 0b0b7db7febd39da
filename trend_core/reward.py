"""Reward ensemble and the Bradley-Terry preference loss (paper eqs. 1-2).

Labels are stored as y = P(sigma_1 preferred) in {0, 0.5, 1}:
0 means sigma_0 > sigma_1 (y~ = (1,0)), 1 means sigma_1 > sigma_0, 0.5 means "equal".
"No preference" answers never enter the dataset.
"""

from __future__ import annotations

import numpy as np
import torch
import torch.nn.functional as F
from torch import nn


def mlp(inp: int, out: int, hidden: int, layers: int, act: type[nn.Module] = nn.ReLU) -> nn.Sequential:
    mods: list[nn.Module] = []
    d = inp
    for _ in range(layers):
        mods += [nn.Linear(d, hidden), act()]
        d = hidden
    mods.append(nn.Linear(d, out))
    return nn.Sequential(*mods)


class RewardModel(nn.Module):
    """r_psi(s, a): 3x256 LeakyReLU MLP with a tanh output, as PEBBLE."""

    def __init__(self, obs_dim: int, act_dim: int, hidden: int = 256, layers: int = 3):
        super().__init__()
        self.net = mlp(obs_dim + act_dim, 1, hidden, layers, nn.LeakyReLU)

    def forward(self, obs: torch.Tensor, act: torch.Tensor) -> torch.Tensor:
        return torch.tanh(self.net(torch.cat([obs, act], dim=-1))).squeeze(-1)


def segment_returns(model: RewardModel, obs: torch.Tensor, act: torch.Tensor) -> torch.Tensor:
    """Sum of r_hat over a segment. obs: (N, 2, H, obs_dim), act: (N, 2, H, act_dim) -> (N, 2)."""
    return model(obs, act).sum(-1)


def bradley_terry_logits(returns: torch.Tensor) -> torch.Tensor:
    """The two segment returns are the logits of P[sigma_i > sigma_j] (eq. 1)."""
    return returns


def preference_loss(returns: torch.Tensor, y: torch.Tensor) -> torch.Tensor:
    """Per-pair cross-entropy of eq. 2 with soft target (1-y, y). returns: (N, 2), y: (N,)."""
    logp = F.log_softmax(bradley_terry_logits(returns), dim=-1)
    return -((1.0 - y) * logp[:, 0] + y * logp[:, 1])


def binary_preference_loss(p_second: torch.Tensor, y: torch.Tensor, eps: float = 1e-6) -> torch.Tensor:
    """The same cross-entropy from P[sigma_1 > sigma_0] instead of returns (selection only)."""
    p = p_second.clamp(eps, 1 - eps)
    return -((1.0 - y) * torch.log1p(-p) + y * torch.log(p))


def prob_second_preferred(returns: torch.Tensor) -> torch.Tensor:
    """P_psi[sigma_1 > sigma_0] from segment returns (N, 2)."""
    return torch.softmax(returns, dim=-1)[:, 1]


class RewardEnsemble(nn.Module):
    """K reward models with different initialisations (seeded per member)."""

    def __init__(self, obs_dim: int, act_dim: int, k: int = 3, hidden: int = 256, layers: int = 3,
                 seed: int = 0):
        super().__init__()
        members = []
        for i in range(k):
            torch.manual_seed(seed * 1000 + i)  # different init per member: source of diversity
            members.append(RewardModel(obs_dim, act_dim, hidden, layers))
        self.members = nn.ModuleList(members)

    def __len__(self) -> int:
        return len(self.members)

    @torch.no_grad()
    def reward(self, obs: torch.Tensor, act: torch.Tensor, pessimism: float = 0.0) -> torch.Tensor:
        """Ensemble-mean r_hat, used to relabel the replay buffer. With ``pessimism`` = beta > 0
        (beyond the paper, sac.reward_pessimism): mean - beta * std over the members, so the policy
        is not drawn to where the models disagree, i.e. where their labels did not reach."""
        r = torch.stack([m(obs, act) for m in self.members])
        if pessimism > 0:
            return r.mean(0) - pessimism * r.std(0)
        return r.mean(0)

    @torch.no_grad()
    def preference_probs(self, obs: torch.Tensor, act: torch.Tensor) -> torch.Tensor:
        """P[sigma_1 > sigma_0] per member: (K, N). obs: (N, 2, H, obs_dim)."""
        return torch.stack([prob_second_preferred(segment_returns(m, obs, act)) for m in self.members])


def ranking_agreement(true_returns: np.ndarray, pred_returns: np.ndarray) -> tuple[float, float]:
    """How well predicted segment returns order segments like their true returns: the share of
    segment pairs (with a strict true preference) ranked the same way, and the correlation."""
    dt = true_returns[:, None] - true_returns[None, :]
    dp = pred_returns[:, None] - pred_returns[None, :]
    strict = np.triu(dt != 0, 1)
    acc = float(((dt > 0) == (dp > 0))[strict].mean()) if strict.any() else float("nan")
    ok = true_returns.std() > 0 and pred_returns.std() > 0
    corr = float(np.corrcoef(true_returns, pred_returns)[0, 1]) if ok else float("nan")
    return acc, corr
