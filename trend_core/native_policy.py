"""The actor's policy forward pass as compiled code (``actor.policy_kernel``): `native/policy.c`, built
with the machine's C compiler on first use and cached, called through ctypes.

An actor steps a few envs at a time, so its policy call is a (num_envs, 39) input through the 3x256
network: on those shapes BLAS reads the weights once per row, and the numpy temporaries of the
Gaussian head cost a microsecond or two each. The kernel reads the weights once per 4 rows and does the
head in the same call (`native/policy.c` says how). Where no compiler works it is not available, and
"auto" acts through numpy instead, with a warning.

The build is cached by the hash of the source, the compiler, its flags and the CPU (``-march=native``
code is only valid on the CPU it was built for), in ``$TREND_CACHE_DIR`` (default
``~/.cache/trend``), else the temp directory; only a directory that is ours and writable by no one else
(a library loaded from it runs as us).
"""

from __future__ import annotations

import ctypes
import functools
import hashlib
import os
import platform
import shutil
import subprocess
import tempfile
import warnings
from pathlib import Path

import numpy as np

from trend_core.config import ConfigError

SOURCE = Path(__file__).parent / "native" / "policy.c"
COLS = 16  # the kernel's block of output columns: layer widths are padded to a multiple
MODE_RAW, MODE_MEAN, MODE_SAMPLE = 0, 1, 2
_FLAGS = (["-O3", "-march=native"], ["-O3"])  # -march=native first; some compilers/targets lack it


def _cpu_id() -> str:
    """What -march=native code depends on: the CPU's model and feature flags."""
    try:
        lines = Path("/proc/cpuinfo").read_text().splitlines()
        keep = [ln for ln in lines if ln.split(":")[0].strip() in ("model name", "flags", "Features")]
        return "\n".join(dict.fromkeys(keep))
    except OSError:
        return f"{platform.machine()} {platform.processor()}"


def _private(d: Path) -> bool:
    """Ours and writable by nobody else: a library loaded from here runs as us."""
    st = d.stat()
    return (not hasattr(os, "getuid") or st.st_uid == os.getuid()) and not st.st_mode & 0o022


def _cache_dir() -> Path:
    for d in (os.environ.get("TREND_CACHE_DIR"), Path.home() / ".cache" / "trend",
              Path(tempfile.gettempdir()) / f"trend-{os.getuid() if hasattr(os, 'getuid') else 'user'}"):
        if not d:
            continue
        d = Path(d) / "native"
        try:
            d.mkdir(mode=0o700, parents=True, exist_ok=True)
            if os.access(d, os.W_OK) and _private(d):
                return d
        except OSError:
            continue
    raise OSError("no private writable cache directory (set TREND_CACHE_DIR)")


def _command(cc: str, flags: list[str], out: Path) -> list[str]:
    # -ffp-contract=fast: multiply-adds as FMA instructions (ISO C mode would turn them off)
    return [cc, *flags, "-std=c99", "-ffp-contract=fast", "-fPIC", "-shared", "-o", str(out), str(SOURCE), "-lm"]


def _compile(cc: str, flags: list[str], out: Path) -> str | None:
    """Builds the shared library at ``out`` (atomically: another process may be building it too);
    the compiler's complaint if it failed."""
    tmp = out.with_name(f"{out.name}.{os.getpid()}.tmp")
    cmd = _command(cc, flags, tmp)
    try:
        r = subprocess.run(cmd, capture_output=True, text=True, timeout=120)
    except (OSError, subprocess.TimeoutExpired) as e:
        return f"{' '.join(cmd)}: {e}"
    if r.returncode != 0:
        tmp.unlink(missing_ok=True)
        return f"{' '.join(cmd)}: {r.stderr.strip()[-500:]}"
    os.replace(tmp, out)
    return None


@functools.cache
def load() -> tuple[ctypes._CFuncPtr | None, str]:
    """(the kernel's entry point, "") or (None, why it is not available). Once per process."""
    cc = os.environ.get("CC") or "cc"
    if shutil.which(cc) is None:
        return None, f"no C compiler ({cc!r} not found; set CC)"
    try:
        version = subprocess.run([cc, "--version"], capture_output=True, text=True, timeout=30).stdout
        cache = _cache_dir()
    except (OSError, subprocess.TimeoutExpired) as e:
        return None, str(e)
    errors, source = [], SOURCE.read_text()
    for flags in _FLAGS:
        recipe = [source, version, *_command(cc, flags, Path("out")), _cpu_id()]
        key = hashlib.sha256("\0".join(recipe).encode()).hexdigest()[:16]
        lib_path = cache / f"policy-{key}.so"
        if not lib_path.exists():
            err = _compile(cc, flags, lib_path)
            if err:
                errors.append(err)
                continue
        try:
            fn = ctypes.CDLL(str(lib_path)).trend_policy
        except (OSError, AttributeError) as e:
            errors.append(f"{lib_path}: {e}")
            continue
        fn.restype = ctypes.c_int
        fn.argtypes = [ctypes.c_void_p, ctypes.c_void_p, ctypes.c_void_p, ctypes.c_int]
        return fn, ""
    return None, "; ".join(errors)


def resolve(setting: str) -> str:
    """``actor.policy_kernel`` resolved to "native" or "numpy": "auto" is native where it builds,
    else numpy with a warning; "native" where it cannot build is a configuration error."""
    if setting == "numpy":
        return "numpy"
    fn, why = load()
    if fn is not None:
        return "native"
    if setting == "native":
        raise ConfigError(f"actor.policy_kernel = 'native' but the kernel cannot be built here: {why}")
    warnings.warn(f"actor.policy_kernel = 'auto': acting through numpy, the native kernel is unavailable "
                  f"({why})", RuntimeWarning, stacklevel=2)
    return "numpy"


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
