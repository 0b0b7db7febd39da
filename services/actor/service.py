"""The actor service: steps a Meta-World env with the latest policy and publishes segments.

Roles: ``explore`` (stochastic policy, publishes segments, obeys env-step credits) and ``eval``
(deterministic policy, publishes one EvalReport per episode, no credits). New weights are
adopted between segments, never inside one, so each segment has one policy version.
"""

from __future__ import annotations

import io
import signal
import time

import numpy as np
import torch

from services.bus import trend_pb2 as pb
from services.bus.codec import BadMessage, DropCounter, check_count, parse
from services.bus.keys import Keys
from services.bus.segment_write import SegmentWriter, resolve_segment_write
from services.bus.session import Inbox, open_session
from services.config import ServiceConfig, actor_seed_offset, resolve_actor_id
from trend_core.envs import MetaWorldEnv
from trend_core.exploration import EpisodeNoise
from trend_core.native_policy import resolve as resolve_policy_kernel
from trend_core.sac import Actor as PolicyNet
from trend_core.sac import NumpyPolicy
from trend_core.segments import SegmentRecorder


class ActorService:
    def __init__(self, cfg: ServiceConfig):
        self.cfg = cfg
        ac = cfg.actor
        self.id, self.role = resolve_actor_id(ac.id), ac.role
        self.keys = Keys(cfg.run)
        offset = actor_seed_offset(self.id, ac.seed_offset)
        self.seed = cfg.train.seed * 1_000_000 + offset + (500_000 if self.role == "eval" else 0)
        self.policy_kernel = resolve_policy_kernel(ac.policy_kernel)  # before anything starts
        self.writer = SegmentWriter(cfg.run, self.id, cfg.env.task, native=resolve_segment_write(ac.segment_write))
        n_envs = ac.num_envs if self.role == "explore" else 1
        self.envs = [MetaWorldEnv(cfg.env.task, self.seed + 7919 * i, cfg.env.episode_length) for i in range(n_envs)]
        self.env = self.envs[0]
        sc = cfg.sac
        torch.set_num_threads(1)  # actors are many and small: one thread each
        self.policy = PolicyNet(self.env.obs_dim, self.env.act_dim, sc.hidden, sc.layers, sc.log_std_min,
                                sc.log_std_max)
        self.version = 0
        self.policy_env_steps = 0
        self.have_policy = False
        self.granted = 0
        self.learner_incarnation = -1
        self.policy_incarnation = -1  # the incarnation of the learner that published our weights
        self.sent_steps = 0
        self.seq = 0
        self.episode = 0  # episodes finished
        self.started_episodes = 0
        self.drops = DropCounter()
        self.stop_requested = False
        self.learner_stop = False
        self.rng = np.random.default_rng(self.seed)
        # sac.noise_beta: each env's own coloured noise, a sequence an episode (white: the policy's own)
        self.noise_rng = np.random.default_rng([self.seed, 23])
        torch.manual_seed(self.seed)

    def request_stop(self, *_a) -> None:
        self.stop_requested = True

    # ---- bus -----------------------------------------------------------------------------
    def _open(self) -> None:
        s = self.session = open_session(self.cfg.bus)
        self.policy_inbox = Inbox(s, self.keys.policy, self.drops, maxsize=8)
        self.control_inbox = Inbox(s, self.keys.control, self.drops, maxsize=1000)
        self.token = s.liveliness().declare_token(self.keys.alive(self.role, self.id))
        key = self.keys.segment(self.id) if self.role == "explore" else self.keys.eval(self.id)
        self.pub = s.declare_publisher(key)

    def _fetch_latest_policy(self, wait_s: float) -> None:
        """A late (or restarted) actor asks the learner's queryable for the newest weights."""
        deadline = time.time() + wait_s
        while time.time() < deadline and not self.stop_requested:
            for r in self.session.get(self.keys.policy, timeout=2.0):
                if r.ok is not None:
                    self._adopt(r.ok.payload.to_bytes())
            if self.have_policy:
                return
            self._poll_inboxes()
            if self.have_policy:
                return
            time.sleep(0.2)

    def _adopt(self, payload: bytes) -> None:
        try:
            snap = parse(pb.PolicySnapshot, payload)
            if snap.run != self.cfg.run:
                raise BadMessage("wrong_run", snap.run)
            check_count(snap.version, "policy version")
            check_count(snap.env_steps, "policy env_steps")
            # Versions are compared within one learner incarnation. A snapshot from another one replaces
            # ours only if it is the learner the control stream says is running now (a restart rolls
            # versions back to its checkpoint's), so neither a stale high version nor a stray snapshot
            # can pin this actor to old weights or swap in foreign ones.
            if self.have_policy:
                if snap.incarnation == self.policy_incarnation:
                    if snap.version <= self.version:
                        return
                elif snap.incarnation != self.learner_incarnation:
                    return
            # Eval actors score the evaluated policy (the averaged actor, where the learner keeps one).
            weights = snap.eval_weights if self.role == "eval" and snap.eval_weights else snap.weights
            state = torch.load(io.BytesIO(weights), weights_only=True)  # tensors only: safe
            self.policy.load_state_dict(state)  # validates names and shapes against our network
            if not all(bool(torch.isfinite(v).all()) for v in state.values()):
                raise BadMessage("non_finite", "policy weights")
            sc = self.cfg.sac
            self.np_policy = NumpyPolicy(state, sc.log_std_min, sc.log_std_max, seed=self.seed + int(snap.version),
                                         kernel=self.policy_kernel)
        except BadMessage as e:
            self.drops.add(f"policy:{e.reason}")
            return
        except Exception as e:  # a state dict that does not fit our network
            self.drops.add(f"policy:bad_weights:{type(e).__name__}")
            return
        self.version, self.policy_env_steps, self.have_policy = int(snap.version), int(snap.env_steps), True
        self.policy_incarnation = int(snap.incarnation)

    def _poll_inboxes(self) -> None:
        newest = None
        for _k, payload in self.policy_inbox.drain():
            newest = payload
        self._read_controls()  # first: a restarted learner's incarnation, before its weights
        if newest is not None:
            self._adopt(newest)

    def _read_controls(self) -> None:
        for _k, payload in self.control_inbox.drain():
            try:
                c = parse(pb.Control, payload)
                if c.run != self.cfg.run:
                    raise BadMessage("wrong_run", c.run)
            except BadMessage as e:
                self.drops.add(f"control:{e.reason}")
                continue
            if c.incarnation != self.learner_incarnation:
                # A (re)started learner counts from its checkpoint: adopt its count of our steps.
                self.learner_incarnation = int(c.incarnation)
                self.sent_steps = int(c.received_steps.get(self.id, 0))
            if self.id in c.granted_steps:
                self.granted = int(c.granted_steps[self.id])
            if c.stop:
                self.learner_stop = True

    # ---- acting --------------------------------------------------------------------------
    def _act(self, obs: np.ndarray, deterministic: bool, noise: np.ndarray | None = None) -> np.ndarray:
        """One action for an observation (act_dim,), or a batch of them for (k, obs_dim); ``noise``
        the sampled actions' standard-normal noise, one row each (white from the policy if None)."""
        if not self.have_policy:
            return self.rng.uniform(-1, 1, obs.shape[:-1] + (self.env.act_dim,)).astype(np.float32)
        p = self.np_policy
        return p.mean_action(obs) if deterministic else p.sample(obs, noise)

    def serve(self, max_episodes: int | None = None) -> None:
        self._open()
        signal.signal(signal.SIGTERM, self.request_stop)
        signal.signal(signal.SIGINT, self.request_stop)
        try:
            self._fetch_latest_policy(self.cfg.actor.policy_wait_s)
            while not self.stop_requested and not self.learner_stop:
                if max_episodes is not None and self.episode >= max_episodes:
                    break
                if self.role == "explore":
                    self._explore(max_episodes)
                    break
                self._eval_round()
        finally:
            self.token.undeclare()
            self.session.close()

    def _explore(self, max_episodes: int | None) -> None:
        """Step every env of this actor with one batched policy call per step. Each env holds the
        credit for the segment it is recording; an env without credit waits while the others go
        on. New weights are adopted by an env only when it starts a segment."""
        h = self.cfg.reward.segment_length
        reserved = 0
        states: list[dict | None] = [None] * len(self.envs)
        # one recorder per env, its buffers reused segment after segment (the writer reads them in place)
        recorders = [SegmentRecorder(h, record_physics=self.cfg.actor.record_physics) for _ in self.envs]

        def begin_episode(i: int) -> dict | None:
            if max_episodes is not None and self.started_episodes >= max_episodes:
                return None
            env = self.envs[i]
            rec = recorders[i]
            obs = env.reset()
            rec.start(obs, env, t0=0)
            self.started_episodes += 1
            noise = None
            if self.cfg.sac.noise_beta > 0:
                noise = EpisodeNoise(self.cfg.sac.noise_beta, env.act_dim, env.max_steps, self.noise_rng)
                noise.start()
            return {"obs": obs, "rec": rec, "t": 0, "episode": self.started_episodes - 1, "running": False,
                    "need": min(h, env.max_steps), "version": self.version, "noise": noise}

        for i in range(len(self.envs)):
            states[i] = begin_episode(i)
        while any(st is not None for st in states):
            if self.stop_requested or self.learner_stop:
                return
            for st in states:  # envs waiting at a segment boundary take credit if there is some
                if st is not None and not st["running"] and self.sent_steps + reserved + st["need"] <= self.granted:
                    reserved += st["need"]
                    st["running"], st["version"] = True, self.version
            active = [i for i, st in enumerate(states) if st is not None and st["running"]]
            if not active:
                item = self.control_inbox.get(timeout=0.2)  # out of credit: wait for the learner
                if item is not None:
                    self.control_inbox.put_back(item)
                self._poll_inboxes()
                continue
            noise = None
            if self.cfg.sac.noise_beta > 0:
                noise = np.stack([states[i]["noise"].next() for i in active])
            actions = self._act(np.stack([states[i]["obs"] for i in active]), deterministic=False, noise=noise)
            boundary = False
            for i, action in zip(active, actions, strict=True):
                st, env = states[i], self.envs[i]
                obs, r, s, done = env.step(action)
                st["t"] += 1
                st["obs"] = obs
                rec = st["rec"]
                rec.record(action, obs, r, s, env)
                if not (rec.full or done):
                    continue
                self.pub.put(self.writer.write(rec, st["episode"], st["version"], self.seq, done))
                self.seq += 1
                self.sent_steps += len(rec)
                reserved -= st["need"]
                boundary = True
                if done:
                    self.episode += 1
                    states[i] = begin_episode(i)
                else:
                    rec.start(obs, env, t0=st["t"])
                    st["running"], st["need"] = False, min(h, env.max_steps - st["t"])
            if boundary:
                self._poll_inboxes()  # new weights and credits, between segments only

    def _eval_round(self) -> None:
        """Evaluate one snapshot for eval_episodes episodes, then wait for a newer one that is at
        least eval_every env steps further on."""
        cfg = self.cfg
        self._poll_inboxes()
        if not self.have_policy:
            time.sleep(0.2)
            return
        version, env_steps, incarnation = self.version, self.policy_env_steps, self.policy_incarnation
        for _ in range(cfg.train.eval_episodes):
            obs, done, ok, ret, n = self.env.reset(), False, False, 0.0, 0
            while not done:
                obs, r, s, done = self.env.step(self._act(obs, deterministic=True))
                ok |= s
                ret += r
                n += 1
            rep = pb.EvalReport(run=cfg.run, actor=self.id, policy_version=version, policy_env_steps=env_steps,
                                episode_return=ret, success=ok, episode_length=n)
            self.pub.put(rep.SerializeToString())
            self.episode += 1
            if self.stop_requested:
                return
        while not self.stop_requested and not self.learner_stop:
            self._poll_inboxes()
            if self.policy_incarnation != incarnation:  # a restarted learner: its own first snapshot
                return
            if self.version > version and self.policy_env_steps >= env_steps + cfg.train.eval_every:
                return
            time.sleep(cfg.actor.eval_pause_s or 0.1)
