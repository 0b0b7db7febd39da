"""The run folder: resolved config, metrics (JSONL + CSV), checkpoints written atomically."""

from __future__ import annotations

import csv
import json
import math
import os
import time
from pathlib import Path
from typing import Any

import torch


def _clean(v: Any) -> Any:
    if isinstance(v, float) and not math.isfinite(v):
        return None
    return v


def write_json_atomic(path: Path, obj: Any) -> None:
    """Readers (the status line, healthchecks, tests) never see a half-written file."""
    tmp = path.with_suffix(path.suffix + ".tmp")
    tmp.write_text(json.dumps(obj))
    os.replace(tmp, path)


class RunFolder:
    def __init__(self, path: str | Path):
        self.path = Path(path)
        self.path.mkdir(parents=True, exist_ok=True)
        self.ckpt_dir = self.path / "checkpoints"
        self.ckpt_dir.mkdir(exist_ok=True)
        self.metrics_path = self.path / "metrics.jsonl"
        self.eval_csv = self.path / "eval.csv"

    def clear(self) -> None:
        """Start over: remove metrics and checkpoints of an earlier run in this folder."""
        for p in (self.metrics_path, self.eval_csv, *self.ckpt_dir.glob("ckpt_*.pt")):
            p.unlink(missing_ok=True)

    def write_config(self, cfg) -> None:
        (self.path / "config.json").write_text(cfg.model_dump_json(indent=2))

    def log(self, kind: str, **fields: Any) -> None:
        rec = {"kind": kind, "time": time.time(), **{k: _clean(v) for k, v in fields.items()}}
        with open(self.metrics_path, "a") as f:
            f.write(json.dumps(rec) + "\n")
        if kind == "eval":
            new = not self.eval_csv.exists()
            with open(self.eval_csv, "a", newline="") as f:
                w = csv.writer(f)
                if new:
                    w.writerow(["env_steps", "success_rate", "mean_return"])
                w.writerow([fields["env_steps"], fields["success_rate"], fields["mean_return"]])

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
        if not self.metrics_path.exists():
            return
        keep = [line for line in self.metrics_path.read_text().splitlines()
                if line.strip() and json.loads(line).get("env_steps", 0) <= env_steps]
        self.metrics_path.write_text("".join(line + "\n" for line in keep))
        if self.eval_csv.exists():
            rows = list(csv.reader(self.eval_csv.open()))
            kept = [rows[0]] + [r for r in rows[1:] if int(r[0]) <= env_steps]
            with open(self.eval_csv, "w", newline="") as f:
                csv.writer(f).writerows(kept)

    def save_checkpoint(self, state: dict, env_steps: int, keep: int = 2) -> Path:
        """Write to a temp file and rename, so a crash never leaves a half-written checkpoint."""
        target = self.ckpt_dir / f"ckpt_{env_steps:09d}.pt"
        tmp = target.with_suffix(".tmp")
        torch.save(state, tmp)
        os.replace(tmp, target)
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
