"""Which kernels the learner runs: the optimiser's and the reward ensemble's (compiled or eager).

Adam: fused (one kernel per parameter group and step) runs 2.3x faster than torch's multi-tensor
("foreach") Adam on the learner's shapes and is deterministic. It rounds differently from the
foreach and per-parameter kernels used before it, so runs made before it re-run bit for bit only
at the commit their provenance records. Where no fused kernel exists (an older torch, an unusual
device) it falls back to foreach.

Compiled: the reward ensemble's training forward pass through torch.compile (Inductor), which
fuses each layer's activation and dtype casts into one pass over the (K, rows, 256) activations
(reward.compile), and SAC's two loss graphs, critic and actor, each forward and backward
(sac.compile). A compiled function is tried once, forward and backward, on a small input; where
that fails (no C++ compiler, an unsupported platform) the eager function is used, with a warning.
"""

from __future__ import annotations

import warnings
from collections.abc import Callable, Iterable
from typing import Any

import torch

from trend_core.provenance import cpu_has_native_bf16


def use_bf16(setting: bool | str, device: torch.device) -> bool:
    """``reward.bf16`` / ``sac.bf16`` resolved: "auto" is bf16 where the device computes it in hardware
    (a CUDA GPU with bf16, a CPU with AMX or AVX-512 BF16), else fp32. An explicit true on a device
    without it is kept (a run repeats its config), with a warning: it is several times slower there."""
    native = torch.cuda.is_bf16_supported() if device.type == "cuda" else (
        device.type == "cpu" and cpu_has_native_bf16())
    if setting == "auto":
        return native
    if setting and not native:
        warnings.warn(f"bf16 autocast on a {device.type} without bf16 units: several times slower than fp32 "
                      'here (bf16 = "auto" picks fp32 on such machines)', RuntimeWarning, stacklevel=3)
    return bool(setting)


def adam(params: Iterable[torch.Tensor], lr: float) -> torch.optim.Adam:
    params = list(params)
    try:
        return torch.optim.Adam(params, lr=lr, fused=True)
    except (RuntimeError, TypeError):  # no fused kernel for this device/dtype or torch version
        return torch.optim.Adam(params, lr=lr, foreach=True)


def _let_gcc_vectorise_loops() -> None:
    """Inductor compiles its CPU kernels with gcc's ``-fno-tree-loop-vectorize`` (its own code is
    vectorised by hand), but ATen's mask-to-bool store, which it emits for every ReLU mask that a
    backward pass saves, is a scalar loop that relies on gcc vectorising it: a (2, 282, 256) mask took
    3.0 ms that way against 0.23 ms without the flag, on this machine. Dropping the flag changes no
    result (no floating-point reduction is vectorised without -fassociative-math). Inductor's
    internals, so patched defensively: where they differ, nothing changes."""
    try:
        from torch._inductor import cpp_builder
    except ImportError:
        return
    orig = getattr(cpp_builder, "_get_optimization_cflags", None)
    if orig is None or getattr(orig, "_trend_patched", False):
        return

    def cflags(*args, **kwargs):
        flags, ldflags = orig(*args, **kwargs)
        return [f for f in flags if f != "fno-tree-loop-vectorize"], ldflags

    cflags._trend_patched = True  # type: ignore[attr-defined]
    cpp_builder._get_optimization_cflags = cflags


class MaybeCompiled:
    """``fn`` compiled (``dynamic``: torch.compile's; None compiles for the first shapes and
    generalises at the first recompile; ``batch_dynamic``: the tensors' leading dimensions are
    dynamic from the start, the rest static), or ``fn`` itself where compiling it fails the self-test.
    The self-test runs at the first call, forward and backward, on ``probe()``'s example arguments
    (None: on the first call's own; the gradients it leaves are the caller's to clear); ``reduce``
    turns ``fn``'s output into the scalar it backpropagates. The RNG state is restored afterwards,
    so a run's random stream does not depend on the self-test."""

    def __init__(self, fn: Callable[..., Any], enabled: bool, probe: Callable[[], tuple] | None,
                 what: str = "the reward ensemble", reduce: Callable[[Any], torch.Tensor] | None = None,
                 options: dict | None = None, dynamic: bool | None = True, batch_dynamic: bool = False):
        self.fn, self.probe, self.what, self.options, self.dynamic = fn, probe, what, options, dynamic
        self.batch_dynamic = batch_dynamic
        self.reduce = reduce or (lambda out: out.float().sum())
        self.compiled: Callable[..., Any] | None = None
        self.state = "pending" if enabled else "eager"

    def _self_test(self, args: tuple) -> None:
        _let_gcc_vectorise_loops()
        try:
            compiled = torch.compile(self.fn, dynamic=self.dynamic, options=self.options)
            with torch.random.fork_rng(devices=[]):
                self.reduce(compiled(*(self.probe() if self.probe is not None else args))).backward()
            self.compiled, self.state = compiled, "compiled"
        except Exception as e:  # noqa: BLE001 - any failure to compile means: run eager
            warnings.warn(f"torch.compile unavailable here ({type(e).__name__}: {str(e)[:200]}); "
                          f"running {self.what} eagerly", RuntimeWarning, stacklevel=3)
            self.state = "eager"

    def __call__(self, *args: Any) -> Any:
        if self.batch_dynamic and self.state != "eager":
            self._mark_batch_dims(args)
        if self.state == "pending":
            self._self_test(args)
        return (self.compiled or self.fn)(*args)

    @staticmethod
    def _mark_batch_dims(args: tuple) -> None:
        # Dynamic in the leading (batch) dimension only, from the first call on: one kernel for every
        # batch split, so a run resumed at any step runs the very kernels it ran before.
        for a in args:
            if isinstance(a, torch.Tensor) and a.ndim:
                torch._dynamo.maybe_mark_dynamic(a, 0)
