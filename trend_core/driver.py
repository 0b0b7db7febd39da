"""``trend train``: the in-process reference loop (env + scripted teacher + learner).

One process, one env, lockstep: every env step is followed by ``updates_per_step`` SAC updates
once learning has started; every ``query.interval_steps`` steps a reward round asks the scripted
teacher about ``query.per_round`` pairs. It is the yardstick for the distributed service.
"""

from __future__ import annotations

import time
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from pathlib import Path

import numpy as np
import torch

from trend_core.config import TrendConfig
from trend_core.demos import load_demos
from trend_core.envs import make_env, task_spec
from trend_core.evaluation import EvalClip, evaluate, scheduled_eval_env, summary
from trend_core.exploration import EpisodeNoise
from trend_core.learner import TrendLearner, resolve_device
from trend_core.runfolder import RunFolder
from trend_core.sac import as_floats
from trend_core.segments import SegmentRecorder
from trend_core.teacher import ScriptedTeacher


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
            **learner.round_record(stats)}


class PhaseClock:
    """Wall seconds the loop spends in each of its phases (BC pretraining, SAC updates, reward rounds,
    evaluations, checkpoints; the rest is acting, env steps and bookkeeping). ``take`` returns the seconds since the
    previous ``take`` and starts a new interval, so a run's ``timing`` rows sum to the time that made its
    kept progress however often it was resumed (a killed process's time after its last checkpoint is
    dropped with that progress). Timing only: nothing it measures feeds back into training."""

    PHASES = ("bc_pretrain", "update", "reward", "eval", "checkpoint")

    def __init__(self) -> None:
        self.start = time.perf_counter()
        self.seconds = dict.fromkeys(self.PHASES, 0.0)

    @contextmanager
    def phase(self, name: str) -> Iterator[None]:
        t = time.perf_counter()
        try:
            yield
        finally:
            self.seconds[name] += time.perf_counter() - t

    def take(self) -> dict[str, float]:
        now = time.perf_counter()
        wall = now - self.start
        out = {f"{k}_s": v for k, v in self.seconds.items()}
        out["other_s"] = wall - sum(self.seconds.values())
        out["wall_s"] = wall
        self.start, self.seconds = now, dict.fromkeys(self.PHASES, 0.0)
        return out


class Trainer:
    def __init__(self, cfg: TrendConfig, run_dir: str | Path, progress: bool = True):
        self.cfg = cfg
        self.run = RunFolder(run_dir, cfg)
        self.progress = progress
        if cfg.train.torch_threads:
            torch.set_num_threads(cfg.train.torch_threads)
        t = cfg.train
        self.env = make_env(cfg.env, t.seed)
        self.eval_env = scheduled_eval_env(cfg)
        spec = task_spec(cfg.env.task)
        self.learner = TrendLearner(cfg, spec.obs_dim, spec.act_dim, load_demos(cfg), resolve_device(t.device))
        self.teacher = ScriptedTeacher(cfg.teacher, np.random.default_rng([cfg.teacher.seed, t.seed]))
        self.rng = np.random.default_rng([t.seed, 17])
        # sac.noise_beta: the acting noise's colour, one sequence an episode (white: torch's own, as before)
        self.noise = (EpisodeNoise(cfg.sac.noise_beta, spec.act_dim, self.env.max_steps,
                                   np.random.default_rng([t.seed, 23])) if cfg.sac.noise_beta > 0 else None)
        self.episode = 0
        self.next_eval_at = 0
        self.next_ckpt_at = t.checkpoint_every
        self.last_update: dict[str, torch.Tensor] = {}
        random_seed = t.seed_actions == "random" or (t.seed_actions == "auto" and self.learner.demos is None)
        self.random_seed_actions = random_seed
        self.clip = EvalClip(self.eval_env, cfg) if t.eval_video else None
        self.clock = PhaseClock()

    # ---- checkpoint --------------------------------------------------------------------
    def state_dict(self) -> dict:
        return {"learner": self.learner.state_dict(), "teacher": self.teacher.state_dict(),
                "driver": {"episode": self.episode, "next_eval_at": self.next_eval_at,
                           "next_ckpt_at": self.next_ckpt_at,
                           "rng": self.rng.bit_generator.state, "env_rng": self.env.rng_state(),
                           "eval_env_rng": self.eval_env.rng_state(),
                           **({"noise_rng": self.noise.rng.bit_generator.state} if self.noise else {})},
                "config": self.cfg.model_dump()}

    def load_state_dict(self, s: dict) -> None:
        self.learner.load_state_dict(s["learner"])
        self.teacher.load_state_dict(s["teacher"])
        d = s["driver"]
        self.episode, self.next_eval_at, self.next_ckpt_at = d["episode"], d["next_eval_at"], d["next_ckpt_at"]
        if "update_credit" in d:  # a checkpoint from before the learner kept the update ledger
            self.learner.update_credit = d["update_credit"]
        self.rng.bit_generator.state = d["rng"]
        self.env.set_rng_state(d["env_rng"])
        self.eval_env.set_rng_state(d["eval_env_rng"])
        if self.noise is not None and "noise_rng" in d:  # checkpoints fall between episodes: the state is all
            self.noise.rng.bit_generator.state = d["noise_rng"]

    def checkpoint(self) -> Path:
        with self.clock.phase("checkpoint"):
            path = self.run.save_checkpoint(self.state_dict(), self.learner.env_steps,
                                            self.cfg.train.checkpoint_keep)
        # Logged after the checkpoint, at its step: a resume truncates rows after the step it resumes from,
        # so every kept row covers time that produced kept progress.
        self.run.log("timing", env_steps=self.learner.env_steps, updates=self.learner.sac.updates,
                     **self.clock.take())
        return path

    def resume(self) -> bool:
        path = self.run.latest_checkpoint()
        if path is None:
            return False
        self.load_state_dict(RunFolder.load_checkpoint(path))
        # A checkpoint written before 2026-12-22 holds its own step as the next one due.
        while self.next_ckpt_at <= self.learner.env_steps:
            self.next_ckpt_at += self.cfg.train.checkpoint_every
        self.run.truncate_metrics_after(self.learner.env_steps)
        return True

    # ---- loop --------------------------------------------------------------------------
    def run_episode(self, on_step: Callable[[np.ndarray], None] | None = None) -> dict[str, float]:
        cfg, lrn = self.cfg, self.learner
        rec = SegmentRecorder(cfg.reward.segment_length, record_physics=False)
        obs = self.env.reset()
        rec.start(obs, t0=0)
        if self.noise is not None:
            self.noise.start()
        ep_ret, ep_succ, t, done, act_sum = 0.0, False, 0, False, 0.0
        while not done:
            if lrn.env_steps < cfg.sac.seed_steps and self.random_seed_actions:
                action = self.rng.uniform(-1, 1, self.env.act_dim).astype(np.float32)
            else:
                action = lrn.act(obs, noise=None if self.noise is None else self.noise.next())
            if on_step is not None:
                on_step(action)
            obs, r, s, done = self.env.step(action)
            act_sum += float(np.sum(action))
            t += 1
            ep_ret += r
            ep_succ |= s
            rec.record(action, obs, r, s)
            lrn.steps_taken(1)
            with self.clock.phase("update"):
                while lrn.updates_owed():
                    self.last_update = lrn.owed_update()
            if rec.full or done:
                lrn.add_segment(rec.emit("local", self.episode, lrn.policy_version))
                rec.start(obs, t0=t)
                if lrn.round_due():  # asked, labelled and trained at once: a lockstep round
                    n_round = lrn.reward_rounds
                    with self.clock.phase("reward"):
                        record = reward_round(lrn, self.teacher)
                    self.run.log("reward", env_steps=lrn.env_steps, asked_at=lrn.env_steps, round=n_round, **record)
        self.episode += 1
        # action_sum fingerprints the episode's actions: equal runs give equal sums.
        return {"episode_return": ep_ret, "episode_success": float(ep_succ), "action_sum": act_sum}

    def evaluate(self) -> dict[str, float]:
        learned = self.learner.reward_rounds > 0 and not self.cfg.train.oracle_reward
        with self.clock.phase("eval"):
            res = summary(evaluate(self.learner, self.eval_env, self.cfg.train.eval_episodes, self.clip,
                                   reward_hat=learned))
            self.run.log("eval", env_steps=self.learner.env_steps, **res)
            if self.clip is not None:
                self.run.video("eval/video", self.clip.take(), self.learner.env_steps,
                               self.cfg.train.eval_video_fps)
        return res

    def train(self, resume: bool = True, on_step: Callable[[np.ndarray], None] | None = None) -> dict:
        cfg, lrn = self.cfg, self.learner
        total = cfg.train.total_steps
        resumed = resume and self.resume()
        if resumed:
            changed = self.run.note_resumed_config(cfg, lrn.env_steps, str(lrn.device))
            self.run.log("resumed", env_steps=lrn.env_steps, changed=changed)
        else:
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
        lrn.total_steps = total
        while not lrn.done():
            last_eval = self._scheduled_eval() or last_eval
            before = lrn.env_steps
            ep = self.run_episode(on_step)
            self.run.log("train", env_steps=lrn.env_steps, episode=self.episode, updates=lrn.sac.updates,
                         labels=lrn.prefs.labels, **ep, **as_floats(self.last_update))
            if bar is not None:
                bar.update(lrn.env_steps - before)
                bar.set_postfix(success=last_eval.get("success_rate"), labels=lrn.prefs.labels, refresh=False)
            if lrn.env_steps >= self.next_ckpt_at:
                # The checkpoint holds the next due step, and the evaluation due at this one is done
                # before it: a run resumed from it then neither checkpoints nor evaluates this step twice.
                self.next_ckpt_at += cfg.train.checkpoint_every
                last_eval = self._scheduled_eval() or last_eval
                self.checkpoint()
        if cfg.train.online:
            last_eval = self._scheduled_eval() or last_eval
            evaluated = self.run.read_metrics("eval")
            if not evaluated or evaluated[-1]["env_steps"] != lrn.env_steps:
                last_eval = self.evaluate()  # the final policy is always evaluated, even off schedule
        path = self.checkpoint()
        if bar is not None:
            bar.close()
        return {"env_steps": lrn.env_steps, "updates": lrn.sac.updates, "labels": lrn.prefs.labels,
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
        with self.clock.phase("bc_pretrain"):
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
