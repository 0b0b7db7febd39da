"""Measured success rates of Meta-World's scripted experts, cached in a committed file.

`trend tasks` reads the cache so it is instant; `trend tasks --measure` re-measures (a few minutes
for all 50 tasks). An expert that fails often makes demos slower to collect (failed episodes are
replaced) and says the task is harder than its row suggests.
"""

from __future__ import annotations

import json
from pathlib import Path

from trend_core.tasks import TASK_NAMES

CACHE = Path(__file__).with_name("expert_success.json")
WEAK = 0.8  # below this share of successful episodes an expert is named as weak


def measure(task: str, episodes: int = 10, seed: int = 0) -> dict:
    """Run the expert on ``episodes`` seeded episodes (fresh positions each, as in training) and
    count the ones where it succeeds at any step. An episode stops at its first success."""
    import numpy as np

    from trend_core.demos import expert_policy
    from trend_core.envs import MetaWorldEnv

    env = MetaWorldEnv(task, seed)
    policy = expert_policy(task)
    successes, steps_to_success = 0, []
    try:
        for _ in range(episodes):
            obs, done, t = env.reset(), False, 0
            while not done:
                a = np.clip(policy.get_action(obs.astype(np.float64)), -1, 1)
                obs, _r, ok, done = env.step(a)
                t += 1
                if ok:
                    successes += 1
                    steps_to_success.append(t)
                    break
    finally:
        env.close()
    return {"episodes": episodes, "seed": seed, "successes": successes, "success_rate": successes / episodes,
            "median_steps_to_success": int(np.median(steps_to_success)) if steps_to_success else None}


def measure_all(tasks: tuple[str, ...] = TASK_NAMES, episodes: int = 10, seed: int = 0,
                progress=None) -> dict[str, dict]:
    out = {}
    for task in tasks:
        out[task] = measure(task, episodes, seed)
        if progress is not None:
            progress(task, out[task])
    return out


def load(path: Path = CACHE) -> dict[str, dict]:
    return json.loads(path.read_text())["tasks"] if path.exists() else {}


def save(results: dict[str, dict], path: Path = CACHE) -> None:
    from trend_core.provenance import package_versions

    doc = {"measured_with": package_versions(("metaworld", "mujoco", "gymnasium")),
           "tasks": {t: results[t] for t in sorted(results, key=TASK_NAMES.index)}}
    path.write_text(json.dumps(doc, indent=1) + "\n")
