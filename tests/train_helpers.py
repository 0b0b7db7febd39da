"""A tiny `trend train` config file (seconds per run) for tests that drive the CLI end to end."""

from __future__ import annotations

import json
from pathlib import Path

TINY_TRAIN: dict[str, dict[str, object]] = {
    "env": {"episode_length": 100},
    "reward": {"hidden": 32, "segment_length": 20, "epochs": 2},
    "query": {"interval_steps": 100, "per_round": 20},
    "sac": {"batch_size": 32, "hidden": 32, "seed_steps": 100},
    "bc": {"pretrain_steps": 10},
    "train": {"eval_every": 1000, "eval_episodes": 1, "checkpoint_every": 1000, "torch_threads": 1},
}


def write_tiny_train_config(path: Path, **sections: dict[str, object]) -> Path:
    """TINY_TRAIN with each given section's keys replaced or added, written as TOML to `path`."""
    merged = {name: dict(keys) for name, keys in TINY_TRAIN.items()}
    for name, keys in sections.items():
        merged.setdefault(name, {}).update(keys)
    lines = []
    for name, keys in merged.items():
        lines.append(f"[{name}]")
        # JSON's scalars are TOML's for these keys (numbers, strings, lowercase booleans)
        lines += [f"{key} = {json.dumps(value)}" for key, value in keys.items()]
    path.write_text("\n".join(lines) + "\n")
    return path
