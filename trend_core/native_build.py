"""Building our C sources (`trend_core/native/`, `services/bus/native/`) with the machine's C compiler on
first use, and loading them through ctypes.

A build is cached by the hash of its source, the compiler, its flags and the CPU (``-march=native`` code
is only valid on the CPU it was built for), in ``$TREND_CACHE_DIR`` (default ``~/.cache/trend``), else the
temp directory; only a directory that is ours and writable by no one else (a library loaded from it runs
as us). Where no compiler works, :func:`build` says why, and each caller falls back to its Python path.
:func:`load` builds one entry point with its C signature; :func:`resolve` turns a setting
("auto" | "native" | its Python path's name) into whether the compiled code is used.
"""

from __future__ import annotations

import ctypes
import hashlib
import os
import platform
import shutil
import subprocess
import sys
import tempfile
import warnings
from collections.abc import Callable
from pathlib import Path

from trend_core.config import ConfigError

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


def cache_dir() -> Path:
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


def command(cc: str, flags: list[str], source: Path, out: Path) -> list[str]:
    # -ffp-contract=fast: multiply-adds as FMA instructions (ISO C mode would turn them off)
    return [cc, *flags, "-std=c99", "-ffp-contract=fast", "-fPIC", "-shared", "-o", str(out), str(source), "-lm"]


def _compile(cc: str, flags: list[str], source: Path, out: Path) -> str | None:
    """Builds the shared library at ``out`` (atomically: another process may be building it too);
    the compiler's complaint if it failed."""
    tmp = out.with_name(f"{out.name}.{os.getpid()}.tmp")
    cmd = command(cc, flags, source, tmp)
    try:
        r = subprocess.run(cmd, capture_output=True, text=True, timeout=120)
    except (OSError, subprocess.TimeoutExpired) as e:
        return f"{' '.join(cmd)}: {e}"
    if r.returncode != 0:
        tmp.unlink(missing_ok=True)
        return f"{' '.join(cmd)}: {r.stderr.strip()[-500:]}"
    os.replace(tmp, out)
    return None


def build(source: Path, symbol: str) -> tuple[ctypes._CFuncPtr | None, str]:
    """(``symbol`` of ``source`` built and loaded, "") or (None, why it is not available). The library
    is named after the source's stem (``policy.c`` -> ``policy-<hash>.so``)."""
    cc = os.environ.get("CC") or "cc"
    if shutil.which(cc) is None:
        return None, f"no C compiler ({cc!r} not found; set CC)"
    try:
        version = subprocess.run([cc, "--version"], capture_output=True, text=True, timeout=30).stdout
        cache = cache_dir()
    except (OSError, subprocess.TimeoutExpired) as e:
        return None, str(e)
    errors, text = [], source.read_text()
    for flags in _FLAGS:
        recipe = [text, version, *command(cc, flags, Path(source.name), Path("out")), _cpu_id()]
        key = hashlib.sha256("\0".join(recipe).encode()).hexdigest()[:16]
        lib_path = cache / f"{source.stem}-{key}.so"
        if not lib_path.exists():
            err = _compile(cc, flags, source, lib_path)
            if err:
                errors.append(err)
                continue
        try:
            return getattr(ctypes.CDLL(str(lib_path)), symbol), ""
        except (OSError, AttributeError) as e:
            errors.append(f"{lib_path}: {e}")
    return None, "; ".join(errors)


def load(source: Path, symbol: str, restype: type | None, argtypes: list[type],
         little_endian: bool = False) -> tuple[ctypes._CFuncPtr | None, str]:
    """``build`` with the entry point's C signature set. ``little_endian``: the code reads the wire's
    little-endian floats in place, so a big-endian host has none."""
    if little_endian and sys.byteorder != "little":
        return None, "a big-endian host (the wire's floats are little-endian)"
    fn, why = build(source, symbol)
    if fn is not None:
        fn.restype, fn.argtypes = restype, argtypes
    return fn, why


def resolve(setting: str, python: str, loader: Callable[[], tuple[ctypes._CFuncPtr | None, str]], key: str,
            what: str, fallback: str) -> bool:
    """A native setting as whether the compiled code is used: ``python`` (the Python path's name) False,
    without building anything; "native" True, or a configuration error naming ``key`` where ``what``
    cannot be built (``loader``: its cached ``load``); "auto" whether it builds, with a warning saying
    ``fallback`` where it does not."""
    if setting == python:
        return False
    fn, why = loader()
    if fn is None and setting == "native":
        raise ConfigError(f"{key} = 'native' but {what} cannot be built here: {why}")
    if fn is None:
        warnings.warn(f"{key} = {setting!r}: {fallback}, {what} is unavailable ({why})", RuntimeWarning,
                      stacklevel=3)
    return fn is not None
