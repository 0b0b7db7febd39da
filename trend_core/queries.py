"""Segment pool and query selection: uniform and disagreement sampling (PEBBLE / RIME)."""

from __future__ import annotations

from collections import OrderedDict

import numpy as np
import torch

from trend_core.reward import RewardEnsemble, prob_second_preferred
from trend_core.segments import Segment


class SegmentPool:
    """Segments of the most recent ``max_episodes`` episodes, addressable by id."""

    def __init__(self, max_episodes: int = 100):
        self.max_episodes = max_episodes
        self.segments: OrderedDict[int, Segment] = OrderedDict()
        self._episodes: OrderedDict[tuple[str, int], list[int]] = OrderedDict()
        self.next_id = 0

    def __len__(self) -> int:
        return len(self.segments)

    def add(self, seg: Segment) -> int:
        seg.seg_id = self.next_id
        self.next_id += 1
        self.segments[seg.seg_id] = seg
        key = (seg.actor, seg.episode)
        if key not in self._episodes:
            self._episodes[key] = []
            while len(self._episodes) > self.max_episodes:  # drop the oldest episode whole
                _, ids = self._episodes.popitem(last=False)
                for i in ids:
                    self.segments.pop(i, None)
        self._episodes[key].append(seg.seg_id)
        return seg.seg_id

    def get(self, seg_id: int) -> Segment:
        return self.segments[seg_id]

    def ids(self) -> np.ndarray:
        return np.fromiter(self.segments.keys(), dtype=np.int64, count=len(self.segments))

    def stack(self, ids: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(len(ids), H, obs_dim) observations before each action and (len(ids), H, act_dim) actions."""
        segs = [self.segments[int(i)] for i in ids]
        return np.stack([s.obs[:-1] for s in segs]), np.stack([s.actions for s in segs])

    def state_dict(self) -> dict:
        return {"segments": list(self.segments.values()), "episodes": list(self._episodes.items()),
                "next_id": self.next_id}

    def load_state_dict(self, s: dict) -> None:
        self.segments = OrderedDict((seg.seg_id, seg) for seg in s["segments"])
        self._episodes = OrderedDict(s["episodes"])
        self.next_id = s["next_id"]


def uniform_pairs(ids: np.ndarray, n: int, rng: np.random.Generator) -> np.ndarray:
    """n pairs of distinct segment ids drawn uniformly: (n, 2)."""
    if len(ids) < 2:
        raise ValueError("need at least two segments to form a query")
    a = rng.integers(0, len(ids), n)
    b = (a + rng.integers(1, len(ids), n)) % len(ids)  # never the same segment twice
    return np.stack([ids[a], ids[b]], axis=1)


def disagreement_scores(ensemble: RewardEnsemble, obs: np.ndarray, act: np.ndarray,
                        device: torch.device, chunk: int = 1024) -> np.ndarray:
    """Std over ensemble members of P[sigma_1 > sigma_0]. obs: (N, 2, H, obs_dim)."""
    out = []
    for s in range(0, len(obs), chunk):
        p = ensemble.preference_probs(torch.as_tensor(obs[s:s + chunk], device=device),
                                      torch.as_tensor(act[s:s + chunk], device=device))
        out.append(p.std(0, unbiased=False).cpu().numpy())
    return np.concatenate(out) if out else np.zeros(0)


@torch.no_grad()
def pair_disagreement(ensemble: RewardEnsemble, pool: SegmentPool, pairs: np.ndarray,
                      device: torch.device, chunk: int = 1024) -> np.ndarray:
    """``disagreement_scores`` of (n, 2) pool-id pairs, with each distinct segment's returns computed
    once: candidates are drawn with replacement from at most the pool's ~1,000 segments, so ten
    candidates a query would otherwise run the ensemble on each segment many times over."""
    uniq, inv = np.unique(pairs, return_inverse=True)
    obs, act = pool.stack(uniq)
    returns = torch.cat([ensemble(torch.as_tensor(obs[s:s + chunk], device=device),
                                  torch.as_tensor(act[s:s + chunk], device=device)).sum(-1)
                         for s in range(0, len(uniq), chunk)], dim=1)  # (K, n_unique)
    idx = torch.as_tensor(inv.reshape(pairs.shape), device=device)
    p = prob_second_preferred(returns[:, idx])  # (K, n)
    return p.std(0, unbiased=False).cpu().numpy()


def select_top(scores: np.ndarray, n: int) -> np.ndarray:
    """Indices of the n highest scores, highest first."""
    return np.argsort(-scores, kind="stable")[:n]


def sample_queries(pool: SegmentPool, n: int, rng: np.random.Generator, ensemble: RewardEnsemble | None,
                   device: torch.device, multiplier: int = 10) -> np.ndarray:
    """Pairs to ask about: disagreement sampling when an ensemble is given, else uniform."""
    ids = pool.ids()
    if ensemble is None or len(ensemble) < 2:
        return uniform_pairs(ids, n, rng)
    cand = uniform_pairs(ids, n * multiplier, rng)
    return cand[select_top(pair_disagreement(ensemble, pool, cand, device), n)]
