"""Evaluation: the deterministic policy on fresh episodes, for `trend train`, the learner service's
final evaluation, `trend eval` and its videos. Success of an episode = max of info['success']."""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path

import numpy as np
import torch

from trend_core.config import TrendConfig
from trend_core.envs import FrameRenderer, MetaWorldEnv, make_env, task_spec
from trend_core.learner import TrendLearner
from trend_core.runfolder import RunFolder, config_sections

# Env seeds apart from training's (train.seed): scheduled evaluations, and re-evaluations of a
# checkpoint (`trend eval`) that neither training nor the run's own evaluations used.
SCHEDULED_EVAL_OFFSET = 1_000_003
REEVAL_OFFSET = 2_000_003


def scheduled_eval_env(cfg: TrendConfig) -> MetaWorldEnv:
    """The env of a run's evaluations (every eval_every steps and the final one), in every process."""
    return make_env(cfg.env, cfg.train.seed + SCHEDULED_EVAL_OFFSET)


def eval_seed(cfg: TrendConfig) -> int:
    return cfg.train.seed + REEVAL_OFFSET


def evaluate(learner: TrendLearner, env: MetaWorldEnv, episodes: int,
             on_step: Callable[[int, float, bool], None] | None = None, reward_hat: bool = False) -> dict[str, float]:
    """Deterministic policy; success of an episode = max of info['success'] over its steps.
    ``on_step(episode, return so far, success so far)`` is called after reset and after every step
    (the video recorders render the env's state there). ``reward_hat``: also the episodes' return
    under the learned reward (``mean_r_hat_return``): where it rises while the true return and the
    success fall, the policy is exploiting r_hat rather than failing to follow it."""
    succ, rets, hat = [], [], []
    for ep in range(episodes):
        obs, done, ok, ret = env.reset(), False, False, 0.0
        seen: list[tuple[np.ndarray, np.ndarray]] = []
        if on_step is not None:
            on_step(ep, ret, ok)
        while not done:
            action = learner.act(obs, deterministic=True)
            if reward_hat:
                seen.append((obs, action))
            obs, r, s, done = env.step(action)
            ok |= s
            ret += r
            if on_step is not None:
                on_step(ep, ret, ok)
        succ.append(float(ok))
        rets.append(ret)
        if reward_hat:
            o, a = (np.stack(x).astype(np.float32) for x in zip(*seen, strict=True))
            hat.append(float(learner.reward_of(o, a).sum()))
    out = {"success_rate": float(np.mean(succ)), "mean_return": float(np.mean(rets)),
           "successes": [bool(x) for x in succ], "returns": [float(r) for r in rets]}
    if reward_hat:
        out["mean_r_hat_return"] = float(np.mean(hat))
    return out


def summary(res: dict) -> dict[str, float]:
    """An evaluation's record without its per-episode lists."""
    return {k: v for k, v in res.items() if k not in ("successes", "returns")}


def load_policy(path: str | Path, online: bool = False) -> tuple[TrendConfig, TrendLearner, dict]:
    """A checkpoint's config and policy (from `trend train` or the learner service), on the CPU.
    ``online``: the online actor even where the run evaluates an averaged one (sac.actor_avg_tau)."""
    ck = RunFolder.load_checkpoint(Path(path))
    # Service checkpoints carry their own sections (bus, http, ...) and may carry provenance; the
    # policy needs only the core's.
    cfg = TrendConfig.model_validate(config_sections(ck["config"], TrendConfig))
    spec = task_spec(cfg.env.task)
    learner = TrendLearner(cfg, spec.obs_dim, spec.act_dim, None, torch.device("cpu"))
    learner.sac.load_state_dict(ck["learner"]["sac"])
    if online:
        learner.sac.actor_avg = None
    return cfg, learner, ck


def evaluate_checkpoint(path: str | Path, episodes: int, seed: int | None = None,
                        online: bool = False) -> dict[str, float]:
    """Re-evaluate a checkpoint's policy (from `trend train` or the learner service) on ``episodes``
    fresh episodes. The default env seed (run seed + 2,000,003) is one neither training nor the run's
    scheduled evaluations used, so the figure is an independent estimate of the final success.
    ``online``: the online actor, where the run evaluates an averaged one (sac.actor_avg_tau)."""
    cfg, learner, ck = load_policy(path, online)
    env_seed = eval_seed(cfg) if seed is None else seed
    env = make_env(cfg.env, env_seed)
    try:
        res = evaluate(learner, env, episodes)
    finally:
        env.close()
    return {"checkpoint": str(path), "task": cfg.env.task, "env_steps": int(ck["learner"]["counters"]["env_steps"]),
            "episodes": episodes, "env_seed": env_seed,
            "policy": "averaged" if learner.sac.actor_avg is not None else "online", **res}


class EvalClip:
    """Frames of the first episode of an evaluation (``train.eval_video``), from the task's camera."""

    def __init__(self, env: MetaWorldEnv, cfg: TrendConfig):
        size = cfg.train.eval_video_size
        self.renderer = FrameRenderer(env, size, size, cfg.env.camera)
        self.frames: list[np.ndarray] = []

    def __call__(self, episode: int, ret: float, ok: bool) -> None:
        if episode == 0:
            self.frames.append(self.renderer.render())

    def take(self) -> np.ndarray:
        frames, self.frames = np.stack(self.frames), []
        return frames

    def close(self) -> None:
        self.renderer.close()
