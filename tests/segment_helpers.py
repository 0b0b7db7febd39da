"""Random trajectory segments for the learner's unit tests (shapes only; values carry no task)."""

from __future__ import annotations

import numpy as np

from trend_core.segments import Segment


def random_segment(rng: np.random.Generator, episode: int, h: int, obs_dim: int, act_dim: int) -> Segment:
    return Segment(obs=rng.normal(size=(h + 1, obs_dim)).astype(np.float32),
                   actions=rng.uniform(-1, 1, (h, act_dim)).astype(np.float32),
                   rewards=rng.normal(size=h).astype(np.float32), successes=np.zeros(h, bool),
                   terminals=np.zeros(h, bool), episode=episode)
