"""The scripted noisy teacher (B-Pref style) used by the paper's main experiments.

Rational preference: the segment with the larger (optionally discounted) ground-truth return.
Noise: each strict label is flipped with probability eps (RIME / TREND's noise model).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from trend_core.config import TeacherConfig

NO_PREFERENCE = -1.0  # skipped / "cannot tell": stored, never trained on


@dataclass
class TeacherLabels:
    y: np.ndarray  # (N,) in {0, 0.5, 1} or NO_PREFERENCE
    y_true: np.ndarray  # (N,) rational, noise-free label in {0, 0.5, 1}


def rational_label(r0: np.ndarray, r1: np.ndarray) -> np.ndarray:
    """1 if sigma_1 has the larger return, 0 if sigma_0 does, 0.5 on an exact tie."""
    return np.where(r1 > r0, 1.0, np.where(r1 < r0, 0.0, 0.5)).astype(np.float32)


class ScriptedTeacher:
    def __init__(self, cfg: TeacherConfig, rng: np.random.Generator | None = None):
        self.cfg = cfg
        self.rng = rng if rng is not None else np.random.default_rng(cfg.seed)

    def label(self, rewards0: np.ndarray, rewards1: np.ndarray) -> TeacherLabels:
        """rewards0/1: (N, H) ground-truth per-step rewards of the two segments."""
        cfg = self.cfg
        h = rewards0.shape[1]
        w = cfg.gamma ** np.arange(h - 1, -1, -1, dtype=np.float64)  # myopic teacher: recent steps weigh more
        r0 = (rewards0 * w).sum(1)
        r1 = (rewards1 * w).sum(1)
        y_true = rational_label(rewards0.sum(1), rewards1.sum(1))
        if cfg.beta is None:
            y = rational_label(r0, r1)
        else:  # stochastic Bradley-Terry teacher
            p1 = 1.0 / (1.0 + np.exp(-cfg.beta * (r1 - r0)))
            y = (self.rng.random(len(p1)) < p1).astype(np.float32)
        if cfg.equal_threshold > 0:
            y = np.where(np.abs(r1 - r0) < cfg.equal_threshold, 0.5, y).astype(np.float32)
        flip = (self.rng.random(len(y)) < cfg.eps) & (y != 0.5)
        y = np.where(flip, 1.0 - y, y).astype(np.float32)
        if cfg.skip_threshold > 0:
            y = np.where(np.maximum(rewards0.sum(1), rewards1.sum(1)) < cfg.skip_threshold,
                         NO_PREFERENCE, y).astype(np.float32)
        return TeacherLabels(y=y, y_true=y_true)

    def state_dict(self) -> dict:
        return {"rng": self.rng.bit_generator.state}

    def load_state_dict(self, s: dict) -> None:
        self.rng.bit_generator.state = s["rng"]
