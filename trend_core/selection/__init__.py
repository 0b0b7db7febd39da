"""Which preference pairs each reward model trains on: tri-teaching and its baselines.

A selector sees, for one minibatch, every model's per-pair loss and prediction and returns a
keep-mask per model and the target each model trains towards (which changes only when a strategy
flips labels). Each selector is one module registered by name (``selection.method``):

    none   every model on every pair (PEBBLE)                         none.py
    self   each model on its own small-loss pairs (ablation)          small_loss.py
    tri    model k on peer j's small-loss pairs (TREND, eqs. 3-5)     small_loss.py
    rime   pairs whose ensemble KL is below a dynamic bound (RIME)    rime.py

Adding one: a module with a class following :class:`Selector`, decorated with ``@register("name")``,
imported below, and the name added to ``selection.method``'s choices in trend_core/config.py.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any, Protocol

import torch

from trend_core.config import SelectionConfig


@dataclass
class Selection:
    mask: torch.Tensor  # (K, N) bool: model k trains on pair i
    target: torch.Tensor  # (K, N) float: y each model trains towards (flips applied)


class Selector(Protocol):
    """What the reward trainer asks of a selector."""

    def start_round(self, fresh_models: bool) -> None:
        """A reward round begins (``fresh_models``: the ensemble was just re-initialised)."""

    def end_epoch(self) -> None:
        """One pass over the data is over (selectors with running statistics update them here)."""

    def inputs_for(self, k: int, num_models: int) -> set[int]:
        """Which models' outputs the selection for model k looks at (saves forward passes)."""

    def reads_own_outputs(self) -> bool:
        """Whether model k's selection reads model k's own outputs (if not, the trainer may select
        before model k's forward pass and backpropagate through the selected pairs only)."""

    def select(self, losses: torch.Tensor, probs: torch.Tensor, y: torch.Tensor, epoch: int,
               fold: torch.Tensor | None = None) -> Selection:
        """losses, probs: (K, N) per-model loss and P[sigma_1 > sigma_0]; y: (N,) labels; epoch: the
        epoch within what the selector's warm-up counts; fold: (N,) dataset index mod K."""

    def state_dict(self) -> dict[str, Any]: ...

    def load_state_dict(self, state: dict[str, Any]) -> None: ...


class Stateless:
    """Base of the selectors that keep no state across calls: every hook but the selection is a no-op."""

    def __init__(self, cfg: SelectionConfig):
        self.cfg = cfg

    def start_round(self, fresh_models: bool) -> None:
        pass

    def end_epoch(self) -> None:
        pass

    def reads_own_outputs(self) -> bool:
        return True

    def state_dict(self) -> dict[str, Any]:
        return {}

    def load_state_dict(self, state: dict[str, Any]) -> None:
        pass


SELECTORS: dict[str, type] = {}


def register(name: str):
    def deco(cls: type) -> type:
        SELECTORS[name] = cls
        return cls
    return deco


def make_selector(cfg: SelectionConfig) -> Selector:
    try:
        cls = SELECTORS[cfg.method]
    except KeyError:
        raise ValueError(f"unknown selector {cfg.method!r}; known: {sorted(SELECTORS)}") from None
    return cls(cfg)


def keep_all(losses: torch.Tensor, y: torch.Tensor) -> Selection:
    """Every model on every pair, targets as labelled."""
    return Selection(torch.ones_like(losses, dtype=torch.bool), y.unsqueeze(0).expand(losses.shape[0], -1).clone())


def warmup_ramp(epoch: int, warmup_epochs: int) -> float:
    """0 -> 1 over the first ``warmup_epochs`` epochs (co-teaching's ramp): how far selection is on."""
    return 1.0 if warmup_epochs <= 0 else min(1.0, epoch / warmup_epochs)


def peer_of(k: int, num_models: int) -> int:
    """The model that picks model k's training pairs: 2<-1, 3<-2, 1<-3 in the paper's numbering."""
    return (k - 1) % num_models


def third_of(k: int, num_models: int) -> int:
    """For three models, the one that is neither k nor k's peer."""
    return (k + 1) % num_models


def small_loss_mask(loss: torch.Tensor, rate: float) -> torch.Tensor:
    """Bool mask of the ceil(rate*N) entries with the smallest loss (ties broken by index)."""
    n = loss.shape[-1]
    keep = min(n, max(1, math.ceil(rate * n)))
    idx = torch.argsort(loss, dim=-1, stable=True)[..., :keep]
    mask = torch.zeros_like(loss, dtype=torch.bool)
    return mask.scatter_(-1, idx, True)


def estimate_noise_rate(probs: torch.Tensor, y: torch.Tensor) -> float:
    """Share of non-equal pairs whose label contradicts the ensemble's majority prediction."""
    decided = y != 0.5
    if not decided.any():
        return 0.0
    pred = (probs.mean(0) > 0.5).float()
    return float((pred[decided] != y[decided]).float().mean())


# The registered selectors (imported for their @register side effect).
from trend_core.selection import none, rime, small_loss  # noqa: E402, F401
