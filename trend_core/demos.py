"""Expert demonstrations from Meta-World's scripted policies, saved with their metadata."""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from trend_core.config import TrendConfig
from trend_core.envs import MetaWorldEnv, task_spec


@dataclass
class Demos:
    task: str
    obs: list[np.ndarray]  # per episode (T+1, obs_dim)
    actions: list[np.ndarray]  # per episode (T, act_dim)
    rewards: list[np.ndarray]  # per episode (T,)
    successes: list[bool]
    seeds: list[int]

    def __len__(self) -> int:
        return len(self.actions)

    def transitions(self) -> dict[str, np.ndarray]:
        """Flattened (s, a, r, s') of every episode, for the expert buffer and BC (r: the simulator's)."""
        if not self.actions:
            spec = task_spec(self.task)
            return {"obs": np.zeros((0, spec.obs_dim), np.float32), "act": np.zeros((0, spec.act_dim), np.float32),
                    "reward": np.zeros(0, np.float32), "next_obs": np.zeros((0, spec.obs_dim), np.float32),
                    "terminal": np.zeros(0, bool)}
        return {
            "obs": np.concatenate([o[:-1] for o in self.obs]).astype(np.float32),
            "act": np.concatenate(self.actions).astype(np.float32),
            "reward": np.concatenate(self.rewards).astype(np.float32),
            "next_obs": np.concatenate([o[1:] for o in self.obs]).astype(np.float32),
            "terminal": np.zeros(sum(len(a) for a in self.actions), bool),
        }

    def save(self, path: str | Path) -> None:
        path = Path(path)
        path.parent.mkdir(parents=True, exist_ok=True)
        meta = {"task": self.task, "seeds": self.seeds, "successes": self.successes,
                "policy": task_spec(self.task).expert_policy, "format": 1}
        arrays = {}
        for i in range(len(self)):
            arrays[f"obs_{i}"], arrays[f"actions_{i}"], arrays[f"rewards_{i}"] = (
                self.obs[i], self.actions[i], self.rewards[i])
        with open(path, "wb") as f:  # file handle: np.savez would append ".npz" to other names
            np.savez_compressed(f, meta=np.array(json.dumps(meta)), **arrays)

    @classmethod
    def load(cls, path: str | Path, task: str | None = None) -> Demos:
        with np.load(Path(path), allow_pickle=False) as z:
            meta = json.loads(str(z["meta"]))
            n = len(meta["seeds"])
            d = cls(meta["task"], [z[f"obs_{i}"] for i in range(n)], [z[f"actions_{i}"] for i in range(n)],
                    [z[f"rewards_{i}"] for i in range(n)], list(meta["successes"]), list(meta["seeds"]))
        if task is not None and d.task != task:
            raise ValueError(f"demo file {path} holds {d.task!r} demos, the run is on {task!r}")
        return d

    def take(self, n: int) -> Demos:
        return Demos(self.task, self.obs[:n], self.actions[:n], self.rewards[:n], self.successes[:n],
                     self.seeds[:n])


def expert_policy(task: str):
    from metaworld import policies

    return getattr(policies, task_spec(task).expert_policy)()


def rollout_expert(task: str, seed: int, noise: float = 0.0, rng: np.random.Generator | None = None,
                   env: MetaWorldEnv | None = None) -> tuple[np.ndarray, np.ndarray, np.ndarray, bool]:
    """One full episode of the scripted expert; ``noise`` adds Gaussian action noise."""
    own = env is None
    env = env or MetaWorldEnv(task, seed)
    policy = expert_policy(task)
    rng = rng or np.random.default_rng(seed)
    obs = env.reset()
    obs_l, act_l, rew_l, success = [obs], [], [], False
    while True:
        a = np.clip(policy.get_action(obs.astype(np.float64)), -1, 1).astype(np.float32)
        if noise > 0:
            a = np.clip(a + noise * rng.standard_normal(a.shape), -1, 1).astype(np.float32)
        obs, r, s, trunc = env.step(a)
        obs_l.append(obs)
        act_l.append(a)
        rew_l.append(r)
        success |= s
        if trunc:
            break
    if own:
        env.close()
    return np.stack(obs_l), np.stack(act_l), np.asarray(rew_l, np.float32), success


def collect_demos(task: str, n: int, seed: int = 10_000) -> Demos:
    """n successful expert episodes (a failed one is replaced by the next seed)."""
    demos = Demos(task, [], [], [], [], [])
    s = seed
    while len(demos) < n:
        obs, act, rew, ok = rollout_expert(task, s)
        if ok:
            demos.obs.append(obs)
            demos.actions.append(act)
            demos.rewards.append(rew)
            demos.successes.append(ok)
            demos.seeds.append(s)
        s += 1
        if s - seed > 10 * n + 10:
            raise RuntimeError(f"scripted expert for {task} keeps failing")
    return demos


def load_demos(cfg: TrendConfig) -> Demos | None:
    """The run's demos: ``demos.path`` when set, else recorded now from the scripted expert."""
    n = cfg.num_demos
    if n == 0:
        return None
    if cfg.demos.path:
        d = Demos.load(cfg.demos.path, cfg.env.task)
        if len(d) < n:
            raise ValueError(f"demo file {cfg.demos.path} holds {len(d)} demos, config asks for {n}")
        return d.take(n)
    return collect_demos(cfg.env.task, n, cfg.demos.seed)
