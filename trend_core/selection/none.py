"""No selection: every model trains on every labelled pair (PEBBLE)."""

from __future__ import annotations

import torch

from trend_core.selection import Selection, Stateless, keep_all, register


@register("none")
class NoSelection(Stateless):
    def inputs_for(self, k: int, num_models: int) -> set[int]:
        return {k}

    def select(self, losses: torch.Tensor, probs: torch.Tensor, y: torch.Tensor, epoch: int,
               fold: torch.Tensor | None = None) -> Selection:
        return keep_all(losses, y)
