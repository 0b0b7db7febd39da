"""No selection: every model trains on every labelled pair (PEBBLE)."""

from __future__ import annotations

from typing import Any

import torch

from trend_core.config import RewardConfig
from trend_core.selection import Selection, keep_all, register


@register("none")
class NoSelection:
    def __init__(self, cfg: RewardConfig):
        self.cfg = cfg

    def start_round(self, fresh_models: bool) -> None:
        pass

    def end_epoch(self) -> None:
        pass

    def inputs_for(self, k: int, num_models: int) -> set[int]:
        return {k}

    def select(self, losses: torch.Tensor, probs: torch.Tensor, y: torch.Tensor, epoch: int,
               fold: torch.Tensor | None = None) -> Selection:
        return keep_all(losses, y)

    def state_dict(self) -> dict[str, Any]:
        return {}

    def load_state_dict(self, state: dict[str, Any]) -> None:
        pass
