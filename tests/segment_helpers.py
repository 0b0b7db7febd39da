"""Random trajectory segments and labelled pairs for the learner's unit tests (shapes only; values
carry no task)."""

from __future__ import annotations

import numpy as np

from trend_core.reward_training import PreferenceDataset
from trend_core.segments import Segment


def random_segment(rng: np.random.Generator, episode: int, h: int, obs_dim: int, act_dim: int) -> Segment:
    return Segment(obs=rng.normal(size=(h + 1, obs_dim)).astype(np.float32),
                   actions=rng.uniform(-1, 1, (h, act_dim)).astype(np.float32),
                   rewards=rng.normal(size=h).astype(np.float32), successes=np.zeros(h, bool),
                   terminals=np.zeros(h, bool), episode=episode)


def labelled_pairs(n: int, obs_dim: int, act_dim: int, h: int, seed: int = 0) -> PreferenceDataset:
    """n random pairs labelled (truthfully) by which segment has the larger sum of its first obs feature."""
    rng = np.random.default_rng(seed)
    d = PreferenceDataset(obs_dim, act_dim, h, n)
    obs = rng.normal(size=(n, 2, h, obs_dim)).astype(np.float32)
    act = rng.uniform(-1, 1, (n, 2, h, act_dim)).astype(np.float32)
    y = (obs[:, 1, :, 0].sum(1) > obs[:, 0, :, 0].sum(1)).astype(np.float32)
    d.add(obs, act, y, y)
    return d
