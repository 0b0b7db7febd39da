"""The actor's policy forward pass as compiled code (``actor.policy_kernel``): `native/policy.c`, built
with the machine's C compiler on first use and cached, called through ctypes.

An actor steps a few envs at a time, so its policy call is a (num_envs, 39) input through the 3x256
network: on those shapes BLAS reads the weights once per row, and the numpy temporaries of the
Gaussian head cost a microsecond or two each. The kernel reads the weights once per 4 rows and does the
head in the same call (`native/policy.c` says how). Where no compiler works it is not available, and
"auto" acts through numpy instead, with a warning.

The build and its cache: :mod:`trend_core.native_build`.
"""

from __future__ import annotations

import ctypes
import functools
from pathlib import Path

import numpy as np

from trend_core import native_build

SOURCE = Path(__file__).parent / "native" / "policy.c"
COLS = 16  # the kernel's block of output columns: layer widths are padded to a multiple
MODE_RAW, MODE_MEAN, MODE_SAMPLE = 0, 1, 2


@functools.cache
def load() -> tuple[ctypes._CFuncPtr | None, str]:
    """(the kernel's entry point, "") or (None, why it is not available). Once per process."""
    return native_build.load(SOURCE, "trend_policy", ctypes.c_int,
                             [ctypes.c_void_p, ctypes.c_void_p, ctypes.c_void_p, ctypes.c_int])


def resolve(setting: str) -> str:
    """``actor.policy_kernel`` resolved to "native" or "numpy" (``native_build.resolve``)."""
    native = native_build.resolve(setting, "numpy", load, "actor.policy_kernel", "the native kernel",
                                  "acting through numpy")
    return "native" if native else "numpy"


def _up(n: int, m: int) -> int:
    return -(-n // m) * m


class _Net(ctypes.Structure):  # struct trend_net
    _fields_ = [("L", ctypes.c_int), ("dims", ctypes.c_void_p), ("w", ctypes.c_void_p), ("b", ctypes.c_void_p),
                ("act_dim", ctypes.c_int), ("log_std_min", ctypes.c_float), ("log_std_max", ctypes.c_float)]


class _Rows(ctypes.Structure):  # struct trend_rows
    _fields_ = [("rows", ctypes.c_int), ("x", ctypes.c_void_p), ("h0", ctypes.c_void_p), ("h1", ctypes.c_void_p),
                ("out", ctypes.c_void_p)]


class NativeForward:
    """The network's layers (numpy ``(K, N)`` weights and ``(N,)`` biases, ReLU between them) laid
    out for the kernel, with buffers kept per row count (no allocation on the actor's hot path; the
    ctypes call takes four arguments, each prepared once)."""

    def __init__(self, layers: list[tuple[np.ndarray, np.ndarray]], log_std_min: float, log_std_max: float):
        fn, why = load()
        if fn is None:
            raise RuntimeError(f"native policy kernel unavailable: {why}")
        self.fn = fn
        self.obs_dim = layers[0][0].shape[0]
        self.act_dim = layers[-1][0].shape[1] // 2
        dims, self.weights, self.biases = [self.obs_dim], [], []
        for w, b in layers:
            k, n = w.shape
            wp = np.zeros((dims[-1], _up(n, COLS)), np.float32)
            wp[:k, :n] = w
            bp = np.zeros(wp.shape[1], np.float32)
            bp[:n] = b
            self.weights.append(wp)
            self.biases.append(bp)
            dims.append(wp.shape[1])
        self.widest = max(dims[1:])
        n_layers = len(layers)
        # the structs point into these arrays: they live as long as this object
        self._dims = (ctypes.c_int * len(dims))(*dims)
        self._w = (ctypes.c_void_p * n_layers)(*[w.ctypes.data for w in self.weights])
        self._b = (ctypes.c_void_p * n_layers)(*[b.ctypes.data for b in self.biases])
        self._net = _Net(n_layers, ctypes.addressof(self._dims), ctypes.addressof(self._w),
                         ctypes.addressof(self._b), self.act_dim, log_std_min, log_std_max)
        self._net_ptr = ctypes.addressof(self._net)
        self._rows: dict[int, tuple] = {}

    def _buffers(self, rows: int) -> tuple:
        arrays = (np.zeros((rows, self.obs_dim), np.float32), np.zeros((rows, self.widest), np.float32),
                  np.zeros((rows, self.widest), np.float32), np.zeros((rows, 2 * self.act_dim), np.float32))
        st = _Rows(rows, *[a.ctypes.data for a in arrays])
        out = arrays[3]
        views = {MODE_RAW: out, MODE_MEAN: out.reshape(-1)[: rows * self.act_dim].reshape(rows, self.act_dim)}
        views[MODE_SAMPLE] = views[MODE_MEAN]
        self._rows[rows] = entry = (arrays, st, ctypes.addressof(st), arrays[0], views)
        return entry

    def __call__(self, obs: np.ndarray, mode: int, noise: np.ndarray | None = None) -> np.ndarray:
        """obs (obs_dim,) or (rows, obs_dim) -> per ``mode`` (see policy.c) actions (…, act_dim) or
        mu and squashed log_std side by side (…, 2 act_dim); a fresh array each call."""
        x = np.asarray(obs, np.float32)
        rows = 1 if x.ndim == 1 else x.shape[0]
        entry = self._rows.get(rows) or self._buffers(rows)
        _, _, rows_ptr, xin, views = entry
        xin[...] = x
        nptr = None
        if mode == MODE_SAMPLE:
            noise = np.ascontiguousarray(noise, np.float32)
            if noise.size != rows * self.act_dim:
                raise ValueError(f"noise of {noise.size} values for {rows} rows of {self.act_dim} actions")
            nptr = noise.ctypes.data
        if self.fn(self._net_ptr, rows_ptr, nptr, mode) != 0:
            raise RuntimeError("native policy kernel refused its layout")
        out = views[mode].copy()
        return out[0] if x.ndim == 1 else out
