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

    Steps are written into arrays preallocated for one segment (and physics straight from the
    simulator's state into them), so a step costs a few row copies and ``emit`` one copy per array:
    the actor's per-step bookkeeping is what stands between it and the bare simulator's speed."""

    def __init__(self, seg_len: int, record_physics: bool = True):
        self.seg_len = seg_len
        self.record_physics = record_physics
        self.n = 0
        self.t0 = 0
        self._bufs: dict[str, np.ndarray] | None = None
        self._phys: dict[str, np.ndarray] | None = None
        self.placement = None

    def _allocate(self, obs: np.ndarray, env) -> None:
        h = self.seg_len
        self._bufs = {"obs": np.empty((h + 1, len(obs)), np.float32), "actions": None,
                      "rewards": np.empty(h, np.float32), "successes": np.empty(h, bool)}
        if self.record_physics and env is not None:
            d = env.data
            self._phys = {k: np.empty((h + 1, *np.shape(getattr(d, k))), np.float64)
                          for k in ("qpos", "qvel", "mocap_pos", "mocap_quat")}

    def _capture(self, env, row: int) -> None:
        d = env.data
        for k, buf in self._phys.items():
            buf[row] = getattr(d, k)

    def start(self, obs: np.ndarray, env=None, t0: int = 0) -> None:
        if self._bufs is None:
            self._allocate(obs, env)
        self.n = 0
        self.t0 = t0
        self._bufs["obs"][0] = obs
        self._with_physics = self.record_physics and env is not None and self._phys is not None
        if self._with_physics:
            self._capture(env, 0)
            self.placement = env.placement()

    def record(self, action: np.ndarray, next_obs: np.ndarray, reward: float, success: bool,
               env=None) -> None:
        b, t = self._bufs, self.n
        if b["actions"] is None:
            b["actions"] = np.empty((self.seg_len, np.shape(action)[-1]), np.float32)
        b["actions"][t] = action
        b["rewards"][t] = reward
        b["successes"][t] = success
        b["obs"][t + 1] = next_obs
        if self._with_physics and env is not None:
            self._capture(env, t + 1)
        self.n = t + 1

    @property
    def full(self) -> bool:
        return self.n >= self.seg_len

    def __len__(self) -> int:
        return self.n

    def emit(self, actor: str, episode: int, policy_version: int) -> Segment:
        n, b = self.n, self._bufs
        phys = None
        if self._with_physics:
            p = self._phys
            phys = SegmentPhysics(qpos=p["qpos"][: n + 1].copy(), qvel=p["qvel"][: n + 1].copy(),
                                  mocap_pos=p["mocap_pos"][: n + 1].copy(), mocap_quat=p["mocap_quat"][: n + 1].copy(),
                                  body_pos=self.placement.body_pos, site_pos=self.placement.site_pos)
        return Segment(
            obs=b["obs"][: n + 1].copy(), actions=b["actions"][:n].copy(), rewards=b["rewards"][:n].copy(),
            successes=b["successes"][:n].copy(), terminals=np.zeros(n, bool),
            actor=actor, episode=episode, t0=self.t0, policy_version=policy_version, physics=phys,
        )
