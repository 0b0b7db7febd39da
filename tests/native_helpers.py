"""A service told to use a compiled part on a machine where none builds: the shared shape of the
``*_stops_naming_the_key`` tests of each native setting (actor.policy_kernel, actor.segment_write,
learner.segment_check)."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def start_without_compiler(tmp_path: Path, role: str, setting: str, *args: str,
                           **env: str) -> tuple[subprocess.CompletedProcess, dict]:
    """Runs ``trend <role>`` with ``setting`` (e.g. "actor.segment_write") set to "native" and CC
    pointing nowhere; its completed process and the effective config it wrote."""
    conf = tmp_path / "c.toml"
    conf.write_text('run = "k"\n')
    section, key = setting.split(".")
    full = {**os.environ, "TREND_CACHE_DIR": str(tmp_path / "cache"), "CC": "/nonexistent/cc",
            f"TREND_{section.upper()}__{key.upper()}": "native", **env}
    r = subprocess.run([sys.executable, "-m", "services.cli", role, "-c", str(conf), "--run-dir", str(tmp_path / "run"),
                        *args], cwd=ROOT, env=full, capture_output=True, text=True, timeout=120)
    name = "actor-0" if role == "actor" else role
    return r, json.loads((tmp_path / "run" / "config" / f"{name}.json").read_text())
