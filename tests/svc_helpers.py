"""Shared helpers for the service tests: tiny configs and waiting on a run's status/metrics."""

from __future__ import annotations

import json
import sqlite3
import time
from collections.abc import Callable
from pathlib import Path

TINY_TOML = """
run = "{run}"
[env]
episode_length = 100
[reward]
hidden = 32
segment_length = 20
epochs = 2
[query]
interval_steps = 200
per_round = 20
budget = {max_feedback}
pool_episodes = {pool_episodes}
[sac]
batch_size = 32
hidden = 32
seed_steps = 100
[bc]
pretrain_steps = 20
[train]
total_steps = {steps}
eval_every = 200
eval_episodes = 2
torch_threads = 1
[learner]
publish_every = 40
label_timeout_s = {label_timeout}
checkpoint_every_s = {ckpt_s}
credit_slack = {slack}
reward_training = "{reward_training}"
status_every_s = 0.3
[actor]
policy_wait_s = 5
"""


def write_config(path: Path, run: str = "t", steps: int = 1000, max_feedback: int = 400, label_timeout: float = 5,
                 ckpt_s: float = 60, slack: int = 100, pool_episodes: int = 100, extra: str = "",
                 reward_training: str = "auto") -> Path:
    path.write_text(TINY_TOML.format(run=run, steps=steps, max_feedback=max_feedback, label_timeout=label_timeout,
                                     ckpt_s=ckpt_s, slack=slack, pool_episodes=pool_episodes,
                                     reward_training=reward_training) + extra)
    return path


def status(run_dir: Path) -> dict:
    try:
        return json.loads((run_dir / "status.json").read_text())
    except (FileNotFoundError, json.JSONDecodeError):
        return {}


def metrics(run_dir: Path, kind: str | None = None) -> list[dict]:
    p = run_dir / "metrics.jsonl"
    if not p.exists():
        return []
    out = []
    for line in p.read_text().splitlines():
        try:
            rec = json.loads(line)
        except json.JSONDecodeError:  # a line being written right now
            continue
        if kind is None or rec["kind"] == kind:
            out.append(rec)
    return out


def since_resume(run_dir: Path, kind: str) -> list[dict]:
    """Records of one kind written after the last resume (a first incarnation logs its own)."""
    resumes = metrics(run_dir, "resume")
    t0 = resumes[-1]["time"] if resumes else 0.0
    return [r for r in metrics(run_dir, kind) if r["time"] >= t0]


def wait_for(cond: Callable[[], object], timeout: float, what: str, interval: float = 0.2):
    deadline = time.time() + timeout
    while time.time() < deadline:
        v = cond()
        if v:
            return v
        time.sleep(interval)
    raise AssertionError(f"timed out after {timeout}s waiting for {what}")


def stored_labels(run_dir: Path) -> int:
    db = run_dir / "labeller" / "labels.sqlite3"
    with sqlite3.connect(db) as c:
        return c.execute("SELECT COUNT(*) FROM labels").fetchone()[0]
