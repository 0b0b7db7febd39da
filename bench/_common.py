"""Helpers shared by the benchmarks."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))


def emit(result: dict) -> None:
    """The one JSON line every benchmark ends with."""
    print(json.dumps(result), flush=True)


def spawn_cli(args: list[str], env: dict[str, str] | None = None, log: Path | None = None) -> subprocess.Popen:
    e = dict(os.environ, PYTHONUNBUFFERED="1", MUJOCO_GL=os.environ.get("MUJOCO_GL", "egl"))
    e.update(env or {})
    out = open(log, "wb") if log else subprocess.DEVNULL  # noqa: SIM115 (closed when the child exits)
    return subprocess.Popen([sys.executable, "-m", "services.cli", *args], env=e, cwd=ROOT, stdout=out,
                            stderr=subprocess.STDOUT)
