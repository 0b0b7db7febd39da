"""Network building blocks shared by the reward ensemble and SAC's critics."""

from __future__ import annotations

import math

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


class EnsembleLinear(nn.Module):
    """E independent linear layers applied with one batched matmul: (E, B, in) -> (E, B, out).
    Member i's weight is ``weight[i]`` (in, out), i.e. nn.Linear's weight transposed."""

    def __init__(self, e: int, inp: int, out: int):
        super().__init__()
        self.weight = nn.Parameter(torch.empty(e, inp, out))
        self.bias = nn.Parameter(torch.empty(e, 1, out))
        bound = 1.0 / math.sqrt(inp)  # same init as nn.Linear, per member
        nn.init.uniform_(self.weight, -bound, bound)
        nn.init.uniform_(self.bias, -bound, bound)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return torch.baddbmm(self.bias, x, self.weight)

    def member(self, i: int, x: torch.Tensor) -> torch.Tensor:
        """Member i alone on x (..., in): no other member's matmul is run."""
        return torch.addmm(self.bias[i], x.reshape(-1, x.shape[-1]), self.weight[i]).reshape(*x.shape[:-1], -1)

    @torch.no_grad()
    def set_member(self, i: int, linear: nn.Linear) -> None:
        """Member i takes an nn.Linear's weights (so it starts exactly where that layer would)."""
        self.weight[i].copy_(linear.weight.T)
        self.bias[i, 0].copy_(linear.bias)


class EnsembleLayerNorm(nn.Module):
    """LayerNorm over the features with a separate affine transform per ensemble member."""

    def __init__(self, e: int, dim: int):
        super().__init__()
        self.weight = nn.Parameter(torch.ones(e, 1, dim))
        self.bias = nn.Parameter(torch.zeros(e, 1, dim))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return torch.addcmul(self.bias, F.layer_norm(x, x.shape[-1:]), self.weight)
