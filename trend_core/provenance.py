"""What a result was produced with: the project's commit, Python, library versions, host, device.

Meta-World's maintainers warn that results from different MuJoCo versions are not comparable, so
every run folder's config.json, `trend eval`'s output and the learning benchmark's JSON carry this.
"""

from __future__ import annotations

import platform
import socket
import subprocess
import sys
from importlib import metadata
from pathlib import Path

PACKAGES = ("torch", "mujoco", "metaworld", "gymnasium", "eclipse-zenoh", "protobuf", "google-genai",
            "google-generativeai", "numpy", "tensorboard")
REPO = Path(__file__).resolve().parent.parent


def package_versions(names: tuple[str, ...] = PACKAGES) -> dict[str, str | None]:
    out: dict[str, str | None] = {}
    for name in names:
        try:
            out[name] = metadata.version(name)
        except metadata.PackageNotFoundError:
            out[name] = None  # not installed: recorded as such, never guessed
    return out


def _git(*args: str) -> str | None:
    try:
        res = subprocess.run(["git", "-C", str(REPO), *args], capture_output=True, text=True, timeout=10)
    except (OSError, subprocess.TimeoutExpired):
        return None
    return res.stdout.strip() if res.returncode == 0 else None


def git_state() -> dict[str, str | bool | None]:
    """HEAD of the checkout this code runs from, and whether tracked files differ from it
    (untracked files such as runs/ do not make it dirty). None outside a git checkout."""
    commit = _git("rev-parse", "HEAD")
    if commit is None:
        return {"commit": None, "dirty": None}
    status = _git("status", "--porcelain", "--untracked-files=no")
    return {"commit": commit, "dirty": None if status is None else bool(status)}


def device_info(device: str | None = None) -> dict[str, str | bool | None]:
    """The torch device a run computes on, with the accelerator's (or the CPU's) model name, and
    whether it computes bf16 in hardware: one CPU model name covers machines with and without AMX,
    and their bf16 results (and speed) differ. On a CPU, `isa` is the vector instruction set torch's
    kernels dispatch to (AVX2, AVX512, ...): it sets the order of every fp32 reduction, so two machines
    with the same model name but a different `isa` give different bits for the same seed."""
    info: dict[str, str | bool | None] = {"device": device, "name": None}
    if device and device.startswith("cuda"):
        import torch

        if torch.cuda.is_available():
            info["name"] = torch.cuda.get_device_name(torch.device(device))
            info["bf16_native"] = torch.cuda.is_bf16_supported()
    else:
        info["name"] = _cpu_model()
        info["bf16_native"] = cpu_has_native_bf16()
        info["isa"] = cpu_kernel_isa()
    return info


def cpu_kernel_isa() -> str | None:
    """The instruction set torch's CPU kernels use here (None where torch cannot say)."""
    import torch

    try:
        return torch.backends.cpu.get_cpu_capability()
    except (AttributeError, RuntimeError):
        return None


def cpu_flags() -> frozenset[str]:
    """The CPU's feature flags (Linux's /proc/cpuinfo; empty elsewhere)."""
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith(("flags", "Features")):
                return frozenset(line.split(":", 1)[1].split())
    except OSError:
        pass
    return frozenset()


def cpu_has_native_bf16() -> bool:
    """bf16 matmuls in hardware (AMX or AVX-512 BF16). Without them torch computes bf16 through
    conversions: a 256x256 matmul took 6x fp32's time on an AVX-512 CPU without them."""
    return bool(cpu_flags() & {"amx_bf16", "avx512_bf16"})


def _cpu_model() -> str | None:
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or None


def provenance(device: str | None = None) -> dict:
    return {"git": git_state(), "python": sys.version.split()[0], "packages": package_versions(),
            "host": socket.gethostname(), "platform": platform.platform(), "device": device_info(device)}
