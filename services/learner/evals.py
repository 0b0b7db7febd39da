"""The eval actors' episode reports, gathered into one evaluation per policy snapshot. Pure: no bus."""

from __future__ import annotations

import numpy as np


class EvalAggregator:
    def __init__(self, episodes: int):
        self.episodes = episodes
        self.buffer: dict[int, list[tuple[float, bool, int]]] = {}  # policy env steps -> reports

    def add(self, policy_env_steps: int, episode_return: float, success: bool, policy_version: int) -> dict | None:
        """One episode's report; the evaluation's record once ``episodes`` reports of that snapshot
        are in (reports of several snapshots may interleave), else None."""
        buf = self.buffer.setdefault(policy_env_steps, [])
        buf.append((float(episode_return), bool(success), int(policy_version)))
        if len(buf) < self.episodes:
            return None
        del self.buffer[policy_env_steps]
        return {"env_steps": policy_env_steps, "success_rate": float(np.mean([float(b[1]) for b in buf])),
                "mean_return": float(np.mean([b[0] for b in buf])), "policy_version": buf[-1][2],
                "episodes": len(buf)}
