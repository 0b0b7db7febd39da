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

from trend_core.nets import EnsembleLinear, mlp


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
    """P_psi[sigma_1 > sigma_0] from segment returns (..., 2): one pair, a batch, or one batch per member."""
    return torch.softmax(returns, dim=-1)[..., 1]


class RewardEnsemble(nn.Module):
    """K reward models with different initialisations (seeded per member), held as one module with
    batched weights: one matmul per layer trains or evaluates all K (as SAC's twin critics).

    Member k starts exactly where ``RewardModel`` seeded with ``seed * 1000 + k`` would, and
    ``members[k]`` is member k alone, a callable like a RewardModel."""

    def __init__(self, obs_dim: int, act_dim: int, k: int = 3, hidden: int = 256, layers: int = 3,
                 seed: int = 0, use_action: bool = True):
        super().__init__()
        self.use_action = use_action  # False: r_hat(s), the action ignored (reward.use_action)
        dims = [obs_dim + (act_dim if use_action else 0)] + [hidden] * layers + [1]
        self.layers = nn.ModuleList(EnsembleLinear(k, a, b) for a, b in zip(dims[:-1], dims[1:], strict=True))
        self.k = k
        for i in range(k):
            torch.manual_seed(seed * 1000 + i)  # different init per member: source of diversity
            self.init_member(i)
        self.members = tuple(_Member(self, i) for i in range(k))

    def __len__(self) -> int:
        return self.k

    def init_member(self, i: int) -> None:
        """Fresh weights for member i from the global torch RNG, drawn as RewardModel draws them."""
        for layer in self.layers:
            inp, out = layer.weight.shape[1:]
            layer.set_member(i, nn.Linear(inp, out, device=layer.weight.device))

    def _inputs(self, obs: torch.Tensor, act: torch.Tensor) -> torch.Tensor:
        return torch.cat([obs, act], dim=-1) if self.use_action else obs

    def _hidden(self, x: torch.Tensor, i: int | None) -> torch.Tensor:
        for j, layer in enumerate(self.layers):
            x = layer(x) if i is None else layer.member(i, x)
            if j < len(self.layers) - 1:
                x = F.leaky_relu(x, inplace=True)  # on the matmul output: no new buffer
        return torch.tanh(x).squeeze(-1)

    def forward_each(self, obs: torch.Tensor, act: torch.Tensor) -> torch.Tensor:
        """Member k on its own inputs obs[k], act[k]: (K, ..., d) -> (K, ...) per-step rewards."""
        x = self._inputs(obs, act)
        lead = x.shape[:-1]
        return self._hidden(x.reshape(self.k, -1, x.shape[-1]), None).reshape(lead)

    def forward(self, obs: torch.Tensor, act: torch.Tensor) -> torch.Tensor:
        """Every member on the same inputs: (..., d) -> (K, ...) per-step rewards."""
        x = self._inputs(obs, act)
        lead = x.shape[:-1]
        x = x.reshape(1, -1, x.shape[-1]).expand(self.k, -1, -1)
        return self._hidden(x, None).reshape(self.k, *lead)

    def member_forward(self, i: int, obs: torch.Tensor, act: torch.Tensor) -> torch.Tensor:
        """Member i alone: (..., d) -> (...) per-step rewards."""
        return self._hidden(self._inputs(obs, act), i)

    @torch.no_grad()
    def reward(self, obs: torch.Tensor, act: torch.Tensor, pessimism: float = 0.0,
               member_norm: torch.Tensor | None = None) -> torch.Tensor:
        """Ensemble-mean r_hat, used to relabel the replay buffer. With ``pessimism`` = beta > 0
        (beyond the paper, sac.reward_pessimism): mean - beta * std over the members, so the policy
        is not drawn to where the models disagree, i.e. where their labels did not reach.
        ``member_norm`` (2, K): each member's (shift, scale) over the replay buffer, applied before
        the spread is taken. A Bradley-Terry reward is identified only up to an offset and a scale,
        so raw members differ by constants that carry no disagreement about any state."""
        r = self(obs, act)
        return pessimistic(r, pessimism, member_norm) if pessimism > 0 else r.mean(0)

    @torch.no_grad()
    def member_stats(self, obs: torch.Tensor, act: torch.Tensor, chunk: int = 8192) -> torch.Tensor:
        """(2, K): each member's mean and standard deviation (floored at 1e-6) over these inputs."""
        total = torch.zeros(self.k, dtype=torch.float64, device=obs.device)
        squares = torch.zeros_like(total)
        for s in range(0, len(obs), chunk):
            r = self(obs[s:s + chunk], act[s:s + chunk]).double()
            total += r.sum(1)
            squares += (r * r).sum(1)
        mean = total / len(obs)
        std = (squares / len(obs) - mean * mean).clamp_min(0).sqrt().clamp_min(1e-6)
        return torch.stack([mean, std]).float()

    @torch.no_grad()
    def preference_probs(self, obs: torch.Tensor, act: torch.Tensor) -> torch.Tensor:
        """P[sigma_1 > sigma_0] per member: (K, N). obs: (N, 2, H, obs_dim)."""
        return prob_second_preferred(self(obs, act).sum(-1))

    def _load_from_state_dict(self, state_dict, prefix, *args, **kwargs):
        _stack_member_weights(state_dict, prefix, self.k, len(self.layers))
        super()._load_from_state_dict(state_dict, prefix, *args, **kwargs)


def standardised(r: torch.Tensor, member_norm: torch.Tensor | None) -> torch.Tensor:
    """(K, N) member rewards, each shifted and scaled by its (shift, scale) in ``member_norm`` (2, K);
    as they are where none is given."""
    if member_norm is None:
        return r
    return (r - member_norm[0, :, None]) / member_norm[1, :, None]


def pessimistic(r: torch.Tensor, beta: float, member_norm: torch.Tensor | None = None) -> torch.Tensor:
    """(K, N) member rewards -> (N,): mean - beta * std over the members, each first standardised
    by its (shift, scale) in ``member_norm`` (2, K) where given."""
    r = standardised(r, member_norm)
    return r.mean(0) - beta * r.std(0)


class _Member:
    """Member i of an ensemble as a callable (obs, act) -> per-step reward."""

    def __init__(self, ensemble: RewardEnsemble, i: int):
        self.ensemble, self.i = ensemble, i

    def __call__(self, obs: torch.Tensor, act: torch.Tensor) -> torch.Tensor:
        return self.ensemble.member_forward(self.i, obs, act)


def _stack_member_weights(state: dict, prefix: str, k: int, n_layers: int) -> None:
    """Checkpoints from before the batched ensemble hold K RewardModels (members.i.net.2j.weight,
    nn.Linear layout): stack them into layers.j (in place), so those runs resume."""
    old = f"{prefix}members.0.net.0.weight"
    if old not in state:
        return
    for j in range(n_layers):
        w = [state.pop(f"{prefix}members.{i}.net.{2 * j}.weight") for i in range(k)]
        b = [state.pop(f"{prefix}members.{i}.net.{2 * j}.bias") for i in range(k)]
        state[f"{prefix}layers.{j}.weight"] = torch.stack([x.T for x in w])
        state[f"{prefix}layers.{j}.bias"] = torch.stack(b).unsqueeze(1)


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
