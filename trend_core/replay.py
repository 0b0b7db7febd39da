"""Replay and expert buffers, relabelling, and the BC mixing schedule alpha(t)."""

from __future__ import annotations

from collections.abc import Callable

import numpy as np
import torch


def linear_schedule(step: int, start: float, end: float, steps: int) -> float:
    """start at step 0, end from ``steps`` on, linear in between."""
    frac = min(max(step, 0) / steps, 1.0)
    return start + (end - start) * frac


def expert_fraction(step: int, start: float = 0.5, end: float = 0.25, decay_steps: int = 50_000) -> float:
    """alpha(t): share of each batch from the demos, linear from start to end over decay_steps."""
    return linear_schedule(step, start, end, decay_steps)


class ReplayBuffer:
    """Transitions (s, a, s', not_done) with a reward column the reward model can rewrite."""

    def __init__(self, obs_dim: int, act_dim: int, capacity: int):
        self.capacity = capacity
        self.obs = np.zeros((capacity, obs_dim), np.float32)
        self.next_obs = np.zeros((capacity, obs_dim), np.float32)
        self.act = np.zeros((capacity, act_dim), np.float32)
        self.reward = np.zeros(capacity, np.float32)
        self.not_done = np.ones(capacity, np.float32)
        self.idx = 0
        self.full = False

    def __len__(self) -> int:
        return self.capacity if self.full else self.idx

    def add_batch(self, obs: np.ndarray, act: np.ndarray, next_obs: np.ndarray, reward: np.ndarray,
                  terminal: np.ndarray) -> None:
        n = len(obs)
        pos = (self.idx + np.arange(n)) % self.capacity
        self.obs[pos], self.act[pos], self.next_obs[pos] = obs, act, next_obs
        self.reward[pos] = reward
        self.not_done[pos] = 1.0 - terminal.astype(np.float32)
        self.full = self.full or self.idx + n >= self.capacity
        self.idx = (self.idx + n) % self.capacity

    def relabel(self, reward_fn: Callable[[np.ndarray, np.ndarray], np.ndarray], chunk: int = 8192) -> None:
        """Rewrite every stored reward with reward_fn(obs, act) (the ensemble mean r_hat)."""
        n = len(self)
        for s in range(0, n, chunk):
            e = min(s + chunk, n)
            self.reward[s:e] = reward_fn(self.obs[s:e], self.act[s:e])

    def sample(self, n: int, rng: np.random.Generator) -> dict[str, np.ndarray]:
        i = rng.integers(0, len(self), n)
        return {"obs": self.obs[i], "act": self.act[i], "next_obs": self.next_obs[i],
                "reward": self.reward[i], "not_done": self.not_done[i]}

    def state_dict(self) -> dict:
        n = len(self)
        return {"obs": self.obs[:n].copy(), "act": self.act[:n].copy(), "next_obs": self.next_obs[:n].copy(),
                "reward": self.reward[:n].copy(), "not_done": self.not_done[:n].copy(),
                "idx": self.idx, "full": self.full}

    def load_state_dict(self, s: dict) -> None:
        n = len(s["obs"])
        for k in ("obs", "act", "next_obs", "reward", "not_done"):
            getattr(self, k)[:n] = s[k]
        self.idx, self.full = s["idx"], s["full"]


def to_tensors(batch: dict[str, np.ndarray], device: torch.device) -> dict[str, torch.Tensor]:
    return {k: torch.as_tensor(v, device=device) for k, v in batch.items()}


def concat_batches(a: dict[str, np.ndarray], b: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
    return {k: np.concatenate([a[k], b[k]]) for k in a}
