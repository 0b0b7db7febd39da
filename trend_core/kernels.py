"""Which kernels the learner runs: the optimiser's and the reward ensemble's (compiled or eager).

Adam: fused (one kernel per parameter group and step) runs 2.3x faster than torch's multi-tensor
("foreach") Adam on the learner's shapes and is deterministic. It rounds differently from the
foreach and per-parameter kernels used before it, so runs made before it re-run bit for bit only
at the commit their provenance records. Where no fused kernel exists (an older torch, an unusual
device) it falls back to foreach.

Compiled: the reward ensemble's training forward pass through torch.compile (Inductor), which
fuses each layer's activation and dtype casts into one pass over the (K, rows, 256) activations
(reward.compile). A compiled function is tried once, forward and backward, on a small input; where
that fails (no C++ compiler, an unsupported platform) the eager function is used, with a warning.
"""

from __future__ import annotations

import warnings
from collections.abc import Callable, Iterable

import torch


def adam(params: Iterable[torch.Tensor], lr: float) -> torch.optim.Adam:
    params = list(params)
    try:
        return torch.optim.Adam(params, lr=lr, fused=True)
    except (RuntimeError, TypeError):  # no fused kernel for this device/dtype or torch version
        return torch.optim.Adam(params, lr=lr, foreach=True)


class MaybeCompiled:
    """``fn`` compiled (dynamic shapes), or ``fn`` itself where compiling it fails the self-test.
    ``probe()`` returns example arguments; the self-test runs on them at the first call."""

    def __init__(self, fn: Callable[..., torch.Tensor], enabled: bool, probe: Callable[[], tuple]):
        self.fn, self.probe = fn, probe
        self.compiled: Callable[..., torch.Tensor] | None = None
        self.state = "pending" if enabled else "eager"

    def _self_test(self) -> None:
        try:
            compiled = torch.compile(self.fn, dynamic=True)
            compiled(*self.probe()).float().sum().backward()
            self.compiled, self.state = compiled, "compiled"
        except Exception as e:  # noqa: BLE001 - any failure to compile means: run eager
            warnings.warn(f"torch.compile unavailable here ({type(e).__name__}: {str(e)[:200]}); "
                          "running the reward ensemble eagerly", RuntimeWarning, stacklevel=3)
            self.state = "eager"

    def __call__(self, *args: torch.Tensor) -> torch.Tensor:
        if self.state == "pending":
            self._self_test()
        return (self.compiled or self.fn)(*args)
