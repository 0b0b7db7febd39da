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
    """Cuts an episode into segments of H steps while the actor steps the env.

    Steps are written into arrays preallocated for one segment, and the physics state with one
    ``mj_getState`` call into one row (qpos, qvel, mocap_pos, mocap_quat side by side), so a step
    costs a few row copies and ``emit`` one copy per array: the actor's per-step bookkeeping is what
    stands between it and the bare simulator's speed (``bench/actor.py``)."""

    def __init__(self, seg_len: int, record_physics: bool = True):
        self.seg_len = seg_len
        self.record_physics = record_physics
        self.n = 0
        self.t0 = 0
        # The buffers, allocated on first use and reused for every segment after; rows [0, n] of obs
        # and state and [0, n) of the rest hold the segment being recorded (what wire writers read:
        # services/bus/segment_write.py).
        self.obs: np.ndarray | None = None  # (H+1, obs_dim) float32
        self.actions: np.ndarray | None = None  # (H, act_dim) float32
        self.rewards: np.ndarray | None = None  # (H,) float32
        self.successes: np.ndarray | None = None  # (H,) bool
        self.state: np.ndarray | None = None  # (H+1, nq + nv + 3 nmocap + 4 nmocap) float64
        self.layout: tuple[int, int, int] | None = None  # (nq, nv, nmocap) of the state rows
        self.with_physics = False  # this segment's state rows and placement were captured
        self.placement = None

    def _allocate(self, obs: np.ndarray, env) -> None:
        h = self.seg_len
        self.obs = np.empty((h + 1, len(obs)), np.float32)
        self.rewards = np.empty(h, np.float32)
        self.successes = np.empty(h, bool)
        if self.record_physics and env is not None:
            self.layout = env.state_layout
            self.state = np.empty((h + 1, env.state_size), np.float64)

    def start(self, obs: np.ndarray, env=None, t0: int = 0) -> None:
        if self.obs is None:
            self._allocate(obs, env)
        self.n = 0
        self.t0 = t0
        self.obs[0] = obs
        self.with_physics = env is not None and self.state is not None
        if self.with_physics:
            env.capture_into(self.state[0])
            self.placement = env.placement()

    def record(self, action: np.ndarray, next_obs: np.ndarray, reward: float, success: bool,
               env=None) -> None:
        t = self.n
        if self.actions is None:
            self.actions = np.empty((self.seg_len, np.shape(action)[-1]), np.float32)
        self.actions[t] = action
        self.rewards[t] = reward
        self.successes[t] = success
        self.obs[t + 1] = next_obs
        if self.with_physics and env is not None:
            env.capture_into(self.state[t + 1])
        self.n = t + 1

    @property
    def full(self) -> bool:
        return self.n >= self.seg_len

    def __len__(self) -> int:
        return self.n

    def emit(self, actor: str, episode: int, policy_version: int) -> Segment:
        n = self.n
        phys = None
        if self.with_physics:
            from trend_core.envs import split_state  # envs imports gymnasium: only where physics is kept

            st = split_state(self.state[: n + 1], self.layout)
            phys = SegmentPhysics(qpos=st.qpos, qvel=st.qvel, mocap_pos=st.mocap_pos, mocap_quat=st.mocap_quat,
                                  body_pos=self.placement.body_pos, site_pos=self.placement.site_pos)
        return Segment(
            obs=self.obs[: n + 1].copy(), actions=self.actions[:n].copy(), rewards=self.rewards[:n].copy(),
            successes=self.successes[:n].copy(), terminals=np.zeros(n, bool),
            actor=actor, episode=episode, t0=self.t0, policy_version=policy_version, physics=phys,
        )
