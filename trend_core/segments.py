"""Trajectory segments: the unit actors publish and preference queries compare."""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np


@dataclass
class SegmentPhysics:
    """Enough to re-render every step of the segment: per-step state + episode placement."""

    qpos: np.ndarray  # (H+1, nq)
    qvel: np.ndarray  # (H+1, nv)
    mocap_pos: np.ndarray  # (H+1, nmocap, 3)
    mocap_quat: np.ndarray  # (H+1, nmocap, 4)
    body_pos: np.ndarray  # (nbody, 3)
    site_pos: np.ndarray  # (nsite, 3)


@dataclass
class Segment:
    obs: np.ndarray  # (H+1, obs_dim) float32: obs[t] before action t, obs[H] after the last
    actions: np.ndarray  # (H, act_dim) float32
    rewards: np.ndarray  # (H,) float32 ground-truth env reward (teacher only, never the policy)
    successes: np.ndarray  # (H,) bool
    terminals: np.ndarray  # (H,) bool true terminal (Meta-World: never; truncation is not terminal)
    actor: str = "local"
    episode: int = 0
    t0: int = 0
    policy_version: int = 0
    physics: SegmentPhysics | None = None
    seg_id: int = field(default=-1)  # assigned by the segment pool

    @property
    def length(self) -> int:
        return len(self.actions)

    @property
    def true_return(self) -> float:
        return float(self.rewards.sum())


class SegmentRecorder:
    """Cuts an episode into segments of H steps while the actor steps the env."""

    def __init__(self, seg_len: int, record_physics: bool = True):
        self.seg_len = seg_len
        self.record_physics = record_physics
        self._reset_buffers()

    def _reset_buffers(self) -> None:
        self.obs: list[np.ndarray] = []
        self.actions: list[np.ndarray] = []
        self.rewards: list[float] = []
        self.successes: list[bool] = []
        self.physics: list = []

    def start(self, obs: np.ndarray, env=None, t0: int = 0) -> None:
        self._reset_buffers()
        self.t0 = t0
        self.obs.append(obs)
        if self.record_physics and env is not None:
            self.physics.append(env.capture())
            self.placement = env.placement()

    def record(self, action: np.ndarray, next_obs: np.ndarray, reward: float, success: bool,
               env=None) -> None:
        self.actions.append(np.asarray(action, np.float32))
        self.rewards.append(reward)
        self.successes.append(success)
        self.obs.append(next_obs)
        if self.record_physics and env is not None:
            self.physics.append(env.capture())

    @property
    def full(self) -> bool:
        return len(self.actions) >= self.seg_len

    def __len__(self) -> int:
        return len(self.actions)

    def emit(self, actor: str, episode: int, policy_version: int) -> Segment:
        phys = None
        if self.physics:
            phys = SegmentPhysics(
                qpos=np.stack([p.qpos for p in self.physics]),
                qvel=np.stack([p.qvel for p in self.physics]),
                mocap_pos=np.stack([p.mocap_pos for p in self.physics]),
                mocap_quat=np.stack([p.mocap_quat for p in self.physics]),
                body_pos=self.placement.body_pos,
                site_pos=self.placement.site_pos,
            )
        n = len(self.actions)
        seg = Segment(
            obs=np.stack(self.obs).astype(np.float32),
            actions=np.stack(self.actions).astype(np.float32),
            rewards=np.asarray(self.rewards, np.float32),
            successes=np.asarray(self.successes, bool),
            terminals=np.zeros(n, bool),
            actor=actor, episode=episode, t0=self.t0, policy_version=policy_version, physics=phys,
        )
        return seg
