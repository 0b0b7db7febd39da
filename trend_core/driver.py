"""``trend train``: the in-process reference loop (env + scripted teacher + learner).

One process, one env, lockstep: every env step is followed by ``updates_per_step`` SAC updates
once learning has started; every ``num_interact`` steps a reward round asks the scripted
teacher about ``reward_batch`` pairs. It is the yardstick for the distributed service.
"""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path

import numpy as np
import torch

from trend_core.config import TrendConfig
from trend_core.demos import Demos, collect_demos
from trend_core.envs import FrameRenderer, MetaWorldEnv, task_spec
from trend_core.learner import TrendLearner, resolve_device
from trend_core.runfolder import RunFolder, config_sections
from trend_core.sac import as_floats
from trend_core.segments import SegmentRecorder
from trend_core.teacher import ScriptedTeacher


def load_demos(cfg: TrendConfig) -> Demos | None:
    n = cfg.num_demos
    if n == 0:
        return None
    if cfg.demos.path:
        d = Demos.load(cfg.demos.path, cfg.env.task)
        if len(d) < n:
            raise ValueError(f"demo file {cfg.demos.path} holds {len(d)} demos, config asks for {n}")
        return d.take(n)
    return collect_demos(cfg.env.task, n, cfg.demos.seed)


def evaluate(learner: TrendLearner, env: MetaWorldEnv, episodes: int,
             on_step: Callable[[int, float, bool], None] | None = None) -> dict[str, float]:
    """Deterministic policy; success of an episode = max of info['success'] over its steps.
    ``on_step(episode, return so far, success so far)`` is called after reset and after every step
    (the video recorders render the env's state there)."""
    succ, rets = [], []
    for ep in range(episodes):
        obs, done, ok, ret = env.reset(), False, False, 0.0
        if on_step is not None:
            on_step(ep, ret, ok)
        while not done:
            obs, r, s, done = env.step(learner.act(obs, deterministic=True))
            ok |= s
            ret += r
            if on_step is not None:
                on_step(ep, ret, ok)
        succ.append(float(ok))
        rets.append(ret)
    return {"success_rate": float(np.mean(succ)), "mean_return": float(np.mean(rets)),
            "successes": [bool(x) for x in succ], "returns": [float(r) for r in rets]}


def load_policy(path: str | Path) -> tuple[TrendConfig, TrendLearner, dict]:
    """A checkpoint's config and policy (from `trend train` or the learner service), on the CPU."""
    ck = RunFolder.load_checkpoint(Path(path))
    # Service checkpoints carry their own sections (bus, http, ...) and may carry provenance; the
    # policy needs only the core's.
    cfg = TrendConfig.model_validate(config_sections(ck["config"], TrendConfig))
    spec = task_spec(cfg.env.task)
    learner = TrendLearner(cfg, spec.obs_dim, spec.act_dim, None, torch.device("cpu"))
    learner.sac.load_state_dict(ck["learner"]["sac"])
    return cfg, learner, ck


def evaluate_checkpoint(path: str | Path, episodes: int, seed: int | None = None) -> dict[str, float]:
    """Re-evaluate a checkpoint's policy (from `trend train` or the learner service) on ``episodes``
    fresh episodes. The default env seed (run seed + 2,000,003) is one neither training nor the run's
    scheduled evaluations used, so the figure is an independent estimate of the final success."""
    cfg, learner, ck = load_policy(path)
    env_seed = eval_seed(cfg) if seed is None else seed
    env = MetaWorldEnv(cfg.env.task, env_seed, cfg.env.episode_length)
    try:
        res = evaluate(learner, env, episodes)
    finally:
        env.close()
    return {"checkpoint": str(path), "task": cfg.env.task, "env_steps": int(ck["learner"]["counters"]["env_steps"]),
            "episodes": episodes, "env_seed": env_seed, **res}


def eval_seed(cfg: TrendConfig) -> int:
    return cfg.train.seed + 2_000_003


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


def reward_round(learner: TrendLearner, teacher: ScriptedTeacher) -> dict[str, float]:
    """Ask the scripted teacher about this round's queries, then train the reward ensemble."""
    queries = learner.make_queries()
    r0 = np.stack([learner.pool.get(q.seg0).rewards for q in queries])
    r1 = np.stack([learner.pool.get(q.seg1).rewards for q in queries])
    lab = teacher.label(r0, r1)
    learner.add_labels({q.query_id: float(y) for q, y in zip(queries, lab.y, strict=True)})
    stats = learner.train_reward()
    decided = (lab.y >= 0) & (lab.y_true != 0.5)
    return {"queries": len(queries), "label_noise": float((lab.y[decided] != lab.y_true[decided]).mean()),
            "reward_epochs": stats.epochs, "reward_acc": stats.train_acc, "reward_loss": stats.loss,
            "selected_frac": stats.selected_frac, "clean_ratio": stats.clean_ratio,
            "clean_ratio_last_epoch": stats.clean_ratio_last_epoch,
            "labels_total": len(learner.prefs), **learner.reward_quality()}


class Trainer:
    def __init__(self, cfg: TrendConfig, run_dir: str | Path, progress: bool = True):
        self.cfg = cfg
        self.run = RunFolder(run_dir, cfg)
        self.progress = progress
        if cfg.train.torch_threads:
            torch.set_num_threads(cfg.train.torch_threads)
        t = cfg.train
        self.env = MetaWorldEnv(cfg.env.task, t.seed, cfg.env.episode_length)
        self.eval_env = MetaWorldEnv(cfg.env.task, t.seed + 1_000_003, cfg.env.episode_length)
        self.learner = TrendLearner(cfg, self.env.obs_dim, self.env.act_dim, load_demos(cfg),
                                    resolve_device(t.device))
        self.teacher = ScriptedTeacher(cfg.teacher, np.random.default_rng([cfg.teacher.seed, t.seed]))
        self.rng = np.random.default_rng([t.seed, 17])
        self.episode = 0
        self.next_eval_at = 0
        self.next_ckpt_at = t.checkpoint_every
        self.update_credit = 0.0
        self.last_update: dict[str, torch.Tensor] = {}
        random_seed = t.seed_actions == "random" or (t.seed_actions == "auto" and self.learner.demos is None)
        self.random_seed_actions = random_seed
        self.clip = EvalClip(self.eval_env, cfg) if t.eval_video else None

    # ---- checkpoint --------------------------------------------------------------------
    def state_dict(self) -> dict:
        return {"learner": self.learner.state_dict(), "teacher": self.teacher.state_dict(),
                "driver": {"episode": self.episode, "next_eval_at": self.next_eval_at,
                           "next_ckpt_at": self.next_ckpt_at, "update_credit": self.update_credit,
                           "rng": self.rng.bit_generator.state, "env_rng": self.env.rng_state(),
                           "eval_env_rng": self.eval_env.rng_state()},
                "config": self.cfg.model_dump()}

    def load_state_dict(self, s: dict) -> None:
        self.learner.load_state_dict(s["learner"])
        self.teacher.load_state_dict(s["teacher"])
        d = s["driver"]
        self.episode, self.next_eval_at, self.next_ckpt_at = d["episode"], d["next_eval_at"], d["next_ckpt_at"]
        self.update_credit = d["update_credit"]
        self.rng.bit_generator.state = d["rng"]
        self.env.set_rng_state(d["env_rng"])
        self.eval_env.set_rng_state(d["eval_env_rng"])

    def checkpoint(self) -> Path:
        return self.run.save_checkpoint(self.state_dict(), self.learner.env_steps, self.cfg.train.checkpoint_keep)

    def resume(self) -> bool:
        path = self.run.latest_checkpoint()
        if path is None:
            return False
        self.load_state_dict(RunFolder.load_checkpoint(path))
        self.run.truncate_metrics_after(self.learner.env_steps)
        return True

    # ---- loop --------------------------------------------------------------------------
    def run_episode(self, on_step: Callable[[np.ndarray], None] | None = None) -> dict[str, float]:
        cfg, lrn = self.cfg, self.learner
        rec = SegmentRecorder(cfg.reward.segment_length, record_physics=False)
        obs = self.env.reset()
        rec.start(obs, t0=0)
        ep_ret, ep_succ, t, done, act_sum = 0.0, False, 0, False, 0.0
        while not done:
            if lrn.env_steps < cfg.sac.seed_steps and self.random_seed_actions:
                action = self.rng.uniform(-1, 1, self.env.act_dim).astype(np.float32)
            else:
                action = lrn.act(obs)
            if on_step is not None:
                on_step(action)
            obs, r, s, done = self.env.step(action)
            act_sum += float(np.sum(action))
            t += 1
            ep_ret += r
            ep_succ |= s
            rec.record(action, obs, r, s)
            if lrn.ready_to_update():
                self.update_credit += cfg.sac.updates_per_step
                while self.update_credit >= 1.0:
                    self.last_update = lrn.update()
                    self.update_credit -= 1.0
            if rec.full or done:
                lrn.add_segment(rec.emit("local", self.episode, lrn.policy_version))
                rec.start(obs, t0=t)
                # No round at the very end: its labels could no longer change the policy.
                if lrn.wants_queries() and lrn.env_steps < self.cfg.train.total_steps:
                    self.run.log("reward", env_steps=lrn.env_steps, round=lrn.reward_rounds,
                                 **reward_round(lrn, self.teacher))
        self.episode += 1
        # action_sum fingerprints the episode's actions: equal runs give equal sums.
        return {"episode_return": ep_ret, "episode_success": float(ep_succ), "action_sum": act_sum}

    def evaluate(self) -> dict[str, float]:
        res = evaluate(self.learner, self.eval_env, self.cfg.train.eval_episodes, self.clip)
        res = {k: v for k, v in res.items() if k not in ("successes", "returns")}  # the per-episode lists
        self.run.log("eval", env_steps=self.learner.env_steps, **res)
        if self.clip is not None:
            self.run.video("eval/video", self.clip.take(), self.learner.env_steps, self.cfg.train.eval_video_fps)
        return res

    def train(self, resume: bool = True, on_step: Callable[[np.ndarray], None] | None = None) -> dict:
        cfg, lrn = self.cfg, self.learner
        total = cfg.train.total_steps
        resumed = resume and self.resume()
        if not resumed:
            self.run.clear()
            self.run.write_config(cfg, str(lrn.device))
            bc_losses = self._pretrain()
            if bc_losses:
                self.run.log("bc_pretrain", env_steps=0, steps=len(bc_losses), first_loss=bc_losses[0],
                             final_loss=bc_losses[-1])
        bar = self._bar(total, lrn.env_steps)
        last_eval: dict[str, float] = {}
        if not cfg.train.online:
            last_eval = self.evaluate()
            total = 0
        while lrn.env_steps < total:
            last_eval = self._scheduled_eval() or last_eval
            before = lrn.env_steps
            ep = self.run_episode(on_step)
            self.run.log("train", env_steps=lrn.env_steps, episode=self.episode, updates=lrn.sac.updates,
                         labels=len(lrn.prefs), **ep, **as_floats(self.last_update))
            if bar is not None:
                bar.update(lrn.env_steps - before)
                bar.set_postfix(success=last_eval.get("success_rate"), labels=len(lrn.prefs), refresh=False)
            if lrn.env_steps >= self.next_ckpt_at:
                self.checkpoint()
                self.next_ckpt_at += cfg.train.checkpoint_every
        if cfg.train.online:
            last_eval = self._scheduled_eval() or last_eval
            evaluated = self.run.read_metrics("eval")
            if not evaluated or evaluated[-1]["env_steps"] != lrn.env_steps:
                last_eval = self.evaluate()  # the final policy is always evaluated, even off schedule
        path = self.checkpoint()
        if bar is not None:
            bar.close()
        return {"env_steps": lrn.env_steps, "updates": lrn.sac.updates, "labels": len(lrn.prefs),
                "checkpoint": str(path), **last_eval}

    def _scheduled_eval(self) -> dict[str, float] | None:
        if self.learner.env_steps < self.next_eval_at:
            return None
        self.next_eval_at += self.cfg.train.eval_every
        return self.evaluate()

    def _pretrain(self) -> list[float]:
        steps = self.cfg.bc.pretrain_steps if self.learner.demos is not None else 0
        if not steps:
            return []
        bar = self._bar(steps, 0, desc="BC pretraining")
        losses = self.learner.pretrain_bc(
            progress=(lambda n, loss: (bar.update(n), bar.set_postfix(loss=f"{loss:.4f}", refresh=False)))
            if bar is not None else None)
        if bar is not None:
            bar.close()
        return losses

    def _bar(self, total: int, initial: int, desc: str = "env steps"):
        if not self.progress:
            return None
        from tqdm import tqdm

        return tqdm(total=total, initial=initial, desc=desc, unit="step", dynamic_ncols=True)

    def close(self) -> None:
        if self.clip is not None:
            self.clip.close()
        self.env.close()
        self.eval_env.close()
        self.run.close()
