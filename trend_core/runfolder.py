"""The run folder: config with provenance, metrics (through the sinks), checkpoints written atomically."""

from __future__ import annotations

import json
import os
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np
import torch

from trend_core.sinks import Metrics


def write_json_atomic(path: Path, obj: Any, indent: int | None = None) -> None:
    """Readers (the status line, healthchecks, tests) never see a half-written file."""
    tmp = path.with_suffix(path.suffix + ".tmp")
    tmp.write_text(json.dumps(obj, indent=indent))
    os.replace(tmp, path)


def config_sections(doc: dict, model: type) -> dict:
    """The keys of a stored config (config.json, a checkpoint's) that ``model`` validates, under
    today's names (an older run's renamed keys are moved): drops ``provenance`` and, for the core's
    TrendConfig, the services' own sections."""
    from trend_core.config import migrate_stored

    return {k: v for k, v in migrate_stored(doc).items() if k in model.model_fields}


def _changed_keys(old: dict, new: dict, prefix: str = "") -> list[str]:
    out: list[str] = []
    for k in sorted(set(old) | set(new)):
        a, b = old.get(k), new.get(k)
        if isinstance(a, dict) and isinstance(b, dict):
            out += _changed_keys(a, b, f"{prefix}{k}.")
        elif a != b:
            out.append(f"{prefix}{k}")
    return out


class RunFolder:
    """``cfg`` (the run's TrendConfig) picks the metrics sinks (``train.sinks``); without it the
    default ones. Every metric of a process goes through :meth:`log` (and :meth:`video`)."""

    def __init__(self, path: str | Path, cfg: Any | None = None, sinks: Sequence[str] | None = None):
        self.path = Path(path)
        self.path.mkdir(parents=True, exist_ok=True)
        self.ckpt_dir = self.path / "checkpoints"
        self.ckpt_dir.mkdir(exist_ok=True)
        self.metrics_path = self.path / "metrics.jsonl"
        self.eval_csv = self.path / "eval.csv"
        if sinks is None:
            sinks = cfg.train.sinks if cfg is not None else ("tensorboard",)
        self.metrics = Metrics(self.path, sinks, cfg)

    def clear(self) -> None:
        """Start over: remove metrics and checkpoints of an earlier run in this folder."""
        self.metrics.clear()
        for p in [*self.ckpt_dir.glob("ckpt_*.pt"), *self.path.glob("config.before_*.json")]:
            p.unlink(missing_ok=True)

    def write_config(self, cfg, device: str | None = None) -> None:
        """The config as the run's model dumps it, plus one key, ``provenance`` (commit, versions,
        host, device), which readers that validate the config leave out (:func:`config_sections`)."""
        from trend_core.learner import resolve_device
        from trend_core.provenance import provenance

        device = device or str(resolve_device(cfg.train.device))  # "auto" says nothing afterwards
        doc = {**cfg.model_dump(mode="json"), "provenance": provenance(device)}
        write_json_atomic(self.path / "config.json", doc, indent=2)

    def note_resumed_config(self, cfg, env_steps: int, device: str | None = None) -> list[str]:
        """On a resume: the settings (dotted keys) that differ from the stored config.json. Where any
        do, the old file is kept as ``config.before_<env_steps>.json`` and config.json is rewritten,
        so the folder always names the settings its latest steps ran with."""
        from trend_core.learner import resolve_device

        device = device or str(resolve_device(cfg.train.device))
        path = self.path / "config.json"
        try:
            doc = json.loads(path.read_text())
        except (FileNotFoundError, json.JSONDecodeError):
            doc = {}
        changed = sorted(_changed_keys(config_sections(doc, type(cfg)), cfg.model_dump(mode="json")))
        changed += self._machine_changes(doc, device)
        if changed:
            if path.exists():
                os.replace(path, self.path / f"config.before_{env_steps}.json")
            self.write_config(cfg, device)
        return changed

    def _machine_changes(self, doc: dict, device: str) -> list[str]:
        """``machine.<field>`` for each field of the stored device record (device, model name, bf16
        in hardware, the CPU's kernel instruction set) that differs here. A run resumed on another
        instruction set goes on, but its later steps reproduce bit for bit on neither machine."""
        import warnings

        from trend_core.provenance import device_info

        old = (doc.get("provenance") or {}).get("device") or {}
        now = device_info(device)
        fields = [k for k in sorted(old) if k in now and old[k] != now[k]]
        if fields:
            what = ", ".join(f"{k} {old[k]} -> {now[k]}" for k in fields)
            warnings.warn(f"{self.path}: resumed on another machine ({what}); its steps from here will not "
                          "reproduce bit for bit on either", stacklevel=3)
        return [f"machine.{k}" for k in fields]

    def log(self, kind: str, **fields: Any) -> None:
        self.metrics.log(kind, fields)

    def video(self, tag: str, frames: np.ndarray, env_steps: int, fps: int = 20) -> None:
        self.metrics.video(tag, frames, env_steps, fps)

    def close(self) -> None:
        self.metrics.close()

    def read_metrics(self, kind: str | None = None) -> list[dict]:
        if not self.metrics_path.exists():
            return []
        out = []
        for line in self.metrics_path.read_text().splitlines():
            if line.strip():
                rec = json.loads(line)
                if kind is None or rec["kind"] == kind:
                    out.append(rec)
        return out

    def truncate_metrics_after(self, env_steps: int) -> None:
        """On resume, drop records written after the checkpoint so curves have no duplicates."""
        self.metrics.truncate_after(env_steps)

    def save_checkpoint(self, state: dict, env_steps: int, keep: int = 2) -> Path:
        """Write to a temp file and rename, so a crash never leaves a half-written checkpoint."""
        target = self.ckpt_dir / f"ckpt_{env_steps:09d}.pt"
        tmp = target.with_suffix(".tmp")
        torch.save(state, tmp)
        os.replace(tmp, target)
        # One process writes checkpoints: any other temp file was left by one killed mid-write.
        for stale in self.ckpt_dir.glob("ckpt_*.tmp"):
            stale.unlink(missing_ok=True)
        for old in sorted(self.ckpt_dir.glob("ckpt_*.pt"))[:-keep]:
            old.unlink()
        return target

    def latest_checkpoint(self) -> Path | None:
        ckpts = sorted(self.ckpt_dir.glob("ckpt_*.pt"))
        return ckpts[-1] if ckpts else None

    @staticmethod
    def load_checkpoint(path: Path) -> dict:
        # Our own file (it holds numpy RNG states and dataclasses), so full unpickling is intended.
        return torch.load(path, map_location="cpu", weights_only=False)
