"""The TREND learning object: segments in, queries out, labels in; trains reward and policy.

This is the one object both the in-process driver (``trend train``) and the learner service
feed, and it owns the schedule both follow. It holds no env, no network and no thread. Order of
work over a run:

    BC pretraining on the demos (replaces PEBBLE's unsupervised phase)
    repeat: add_segment(...)                       # actors' data, rewards from r_hat
            steps_taken(n)                         # the update ratio: n env steps earn n * ratio updates
            if round_due(): make_queries() -> labels -> add_labels() -> train_reward()
                            (the next round is due query.interval_steps after this one was asked;
                             train_reward relabels the whole replay buffer; round_record() its metrics)
            while updates_owed(): owed_update()    # SAC + lambda_BC * BC, alpha(t) demo share
    until done(): then the final policy is evaluated
"""

from __future__ import annotations

import copy
import io
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
import torch

from trend_core.config import TrendConfig
from trend_core.demos import Demos
from trend_core.queries import SegmentPool, sample_queries
from trend_core.replay import ReplayBuffer, concat_batches, expert_fraction, linear_schedule, to_tensors
from trend_core.reward import RewardEnsemble, ranking_agreement
from trend_core.reward_training import LabelPrefix, PreferenceDataset, RewardTrainer, RoundStats
from trend_core.sac import SAC
from trend_core.segments import Segment
from trend_core.teacher import NO_PREFERENCE, rational_label


def resolve_device(name: str) -> torch.device:
    if name == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    return torch.device(name)


@dataclass
class Query:
    query_id: int
    seg0: int
    seg1: int
    round: int


class TrendLearner:
    def __init__(self, cfg: TrendConfig, obs_dim: int, act_dim: int, demos: Demos | None = None,
                 device: torch.device | None = None):
        self.cfg = cfg
        self.obs_dim, self.act_dim = obs_dim, act_dim
        self.device = device or resolve_device(cfg.train.device)
        seed = cfg.train.seed
        torch.manual_seed(seed)
        self.rng = np.random.default_rng(seed)
        rc = cfg.reward
        self.ensemble = RewardEnsemble(obs_dim, act_dim, rc.ensemble_size, rc.hidden, rc.layers, seed,
                                      rc.use_action).to(self.device)
        self.reward_trainer = RewardTrainer(self.ensemble, rc, cfg.selection, self.device, seed)
        torch.manual_seed(seed + 1)
        self.sac = SAC(obs_dim, act_dim, cfg.sac, self.device, prior_anchor=cfg.bc.prior_anchor)
        self.replay = ReplayBuffer(obs_dim, act_dim, cfg.sac.replay_capacity)
        self.pool = SegmentPool(cfg.query.pool_episodes)
        qc = cfg.query
        capacity = max(qc.budget, qc.per_round) + qc.per_round
        # reward.demo_pairs: room for them in every round the budget allows, and one more
        capacity += rc.demo_pairs * (-(-qc.budget // qc.per_round) + 1)
        self.prefs = PreferenceDataset(obs_dim, act_dim, rc.segment_length, capacity)
        self.demos = demos if demos is not None and len(demos) > 0 else None
        self.demo_rng = np.random.default_rng([seed, 1_2018])  # its own: the pairs never move other draws
        self._round_demo: dict[str, float] = {}
        self.expert: ReplayBuffer | None = None
        if self.demos is not None:
            t = self.demos.transitions()
            self.expert = ReplayBuffer(obs_dim, act_dim, max(len(t["obs"]), 1000))
            # r_hat relabels these after every reward round; the oracle has none and keeps the
            # simulator's reward the demos were recorded with (what its critic sees when they enter it).
            reward = t["reward"] if cfg.train.oracle_reward else np.zeros(len(t["obs"]), np.float32)
            self.expert.add_batch(t["obs"], t["act"], t["next_obs"], reward, t["terminal"])
        self.env_steps = 0
        self.total_steps = cfg.train.total_steps  # the run's end (a service may be told another)
        self.reward_rounds = 0
        self.feedback_used = 0  # queries answered with a usable label
        self.queries_asked = 0
        self.next_query_id = 0
        self.next_round_at = cfg.sac.seed_steps  # first reward round when seed steps are done
        # The update ratio's ledger: env steps taken once learning has started earn updates_per_step
        # SAC updates each. Learning starts at the segment boundary where the first round is asked
        # (the oracle: where the seed steps are done), so steps taken while that round's labels come
        # are owed too, and paid once the first reward is trained.
        self.learning_from: int | None = None
        self.update_credit = 0.0
        self.pending: dict[int, Query] = {}
        self.late: dict[int, Query] = {}  # abandoned by a round's timeout, still welcome
        self.policy_version = 0
        self.last_round: RoundStats | None = None
        # Labels the last reward round trained on: the ones after them are new to r_hat, so its
        # agreement with them before the next round is a held-out check that needs no ground truth.
        self.labels_trained = 0
        self._new_label_agreement: dict[str, float] = {}
        self.labels_seen: set[int] = set()
        self.reward_norm = (0.0, 1.0)  # (shift, scale): SAC's reward = (r_hat - shift) / scale
        # sac.reward_pessimism: each member's (shift, scale) over replay at the last relabel, (2, K)
        self.member_norm: torch.Tensor | None = None
        self._round_open = False  # between start_reward and land_reward
        self._frozen_reward: RewardEnsemble | None = None

    # ---- data in -------------------------------------------------------------------------
    def add_segment(self, seg: Segment) -> int:
        """Store a segment: its transitions go to replay (reward = current r_hat), itself to the pool."""
        h = seg.length
        obs, nxt = seg.obs[:-1], seg.obs[1:]
        reward = seg.rewards if self.cfg.train.oracle_reward else self.policy_reward(obs, seg.actions)
        self.replay.add_batch(obs, seg.actions, nxt, reward, seg.terminals)
        self.env_steps += h
        if h == self.cfg.reward.segment_length:  # only full-length segments can be compared
            return self.pool.add(seg)
        return -1

    @torch.no_grad()
    def reward_of(self, obs: np.ndarray, act: np.ndarray, pessimism: float = 0.0) -> np.ndarray:
        """r_hat: the ensemble-mean learned reward (minus ``pessimism`` standard deviations of the
        standardised members', see RewardEnsemble.reward)."""
        ensemble = self._frozen_reward or self.ensemble  # a round training on another thread: the last reward
        return ensemble.reward(torch.as_tensor(obs, device=self.device),
                               torch.as_tensor(act, device=self.device), pessimism,
                               self.member_norm if pessimism > 0 else None).cpu().numpy()

    def sac_reward(self, obs: np.ndarray, act: np.ndarray) -> np.ndarray:
        """r_hat as SAC gets it before normalisation: pessimistic when sac.reward_pessimism > 0."""
        return self.reward_of(obs, act, self.cfg.sac.reward_pessimism)

    def policy_reward(self, obs: np.ndarray, act: np.ndarray) -> np.ndarray:
        """The reward SAC trains on: r_hat, normalised when sac.reward_normalize says so."""
        return self._normalised(self.sac_reward(obs, act))

    def _normalised(self, r_hat: np.ndarray) -> np.ndarray:
        shift, scale = self.reward_norm
        return ((r_hat - shift) / scale).astype(np.float32)

    # ---- preference queries --------------------------------------------------------------
    def feedback_left(self) -> int:
        return self.cfg.query.budget - self.queries_asked

    def round_due(self, while_pending: bool = False) -> bool:
        """A reward round is due now. Never at the very last step: its labels could no longer change
        the policy. ``while_pending``: an asynchronous round does not wait for the last one's labels
        (the caller abandons them first; they stay welcome)."""
        return (not self.cfg.train.oracle_reward and self.env_steps >= self.next_round_at
                and self.env_steps < self.total_steps and self.feedback_left() > 0 and len(self.pool) >= 2
                and (while_pending or not self.pending))

    def make_queries(self) -> list[Query]:
        """Pairs to label this round (uniform the first round, disagreement afterwards)."""
        qc = self.cfg.query
        n = min(qc.per_round, self.feedback_left())
        uniform = qc.sampling == "uniform" or (qc.first_round_uniform and self.reward_rounds == 0)
        pairs = sample_queries(self.pool, n, self.rng, None if uniform else self.ensemble, self.device,
                               qc.candidate_multiplier)
        out = []
        for a, b in pairs:
            q = Query(self.next_query_id, int(a), int(b), self.reward_rounds)
            self.next_query_id += 1
            self.pending[q.query_id] = q
            out.append(q)
        self.queries_asked += len(out)
        # The next round is counted from the step this one was asked at, however long its labels take.
        self.next_round_at = self.env_steps + qc.interval_steps
        if self.learning_from is None:
            self.learning_from = self.env_steps
        return out

    def add_labels(self, labels: dict[int, float]) -> int:
        """Labels by query id: y in {0, 0.5, 1}, or NO_PREFERENCE (stored nowhere, not trained on).
        Unknown or repeated ids are ignored (a restarted labeller may resend). Returns how many
        pairs entered the preference dataset."""
        rows = []
        for qid, y in labels.items():
            q = self.pending.pop(qid, None) or self.late.pop(qid, None)
            if q is None or qid in self.labels_seen:
                continue
            self.labels_seen.add(qid)
            if y == NO_PREFERENCE or q.seg0 not in self.pool.segments or q.seg1 not in self.pool.segments:
                continue
            rows.append((q, float(y)))
        if rows:
            s0 = [self.pool.get(q.seg0) for q, _ in rows]
            s1 = [self.pool.get(q.seg1) for q, _ in rows]
            obs = np.stack([np.stack([a.obs[:-1], b.obs[:-1]]) for a, b in zip(s0, s1, strict=True)])
            act = np.stack([np.stack([a.actions, b.actions]) for a, b in zip(s0, s1, strict=True)])
            y_true = rational_label(np.array([a.true_return for a in s0]), np.array([b.true_return for b in s1]))
            self.prefs.add(obs, act, np.array([y for _, y in rows], np.float32), y_true)
            self.feedback_used += len(rows)
        return len(rows)

    def add_recovered_label(self, query_id: int, seg0: Segment, seg1: Segment, y: float) -> bool:
        """A stored label whose query this learner no longer knows (it was asked after the last
        checkpoint, before a crash): the label record carries both segments, so nothing is lost."""
        if query_id in self.labels_seen:
            return False
        self.labels_seen.add(query_id)
        self.pending.pop(query_id, None)
        self.late.pop(query_id, None)
        if y == NO_PREFERENCE or seg0.length != self.cfg.reward.segment_length or seg1.length != seg0.length:
            return False
        obs = np.stack([seg0.obs[:-1], seg1.obs[:-1]])[None]
        act = np.stack([seg0.actions, seg1.actions])[None]
        y_true = rational_label(np.array([seg0.true_return]), np.array([seg1.true_return]))
        self.prefs.add(obs, act, np.array([y], np.float32), y_true)
        self.feedback_used += 1
        return True

    def abandon_pending(self) -> int:
        """Stop waiting for unanswered queries (labeller timeout); their budget stays spent. A label
        that still arrives later is accepted (see ``late``)."""
        n = len(self.pending)
        self.late.update(self.pending)
        self.pending.clear()
        return n

    def retry_round(self) -> None:
        """A round brought no label at all: ask again now rather than query.interval_steps on."""
        self.next_round_at = self.env_steps

    def train_reward(self) -> RoundStats:
        """One reward round on every label so far, then relabel replay (and demos) with r_hat."""
        return self.land_reward(self.start_reward(background=False)())

    def start_reward(self, background: bool = True) -> Callable[[], RoundStats]:
        """A reward round in two halves (train_reward runs both at once): this call opens it on the
        caller's thread and returns its training, which ``land_reward`` takes the result of. With
        ``background``, the training may run on another thread while this one keeps adding data and
        updating SAC: it trains on the labels in at this call (later ones wait for the next round),
        and until it lands, r_hat for new data comes from a copy of the ensemble as it was. Between
        the two halves nothing may checkpoint, ask queries or start another round."""
        if self._round_open:
            raise RuntimeError("a reward round is already open")
        self._round_open = True
        if background:
            self._frozen_reward = copy.deepcopy(self.ensemble)
        self._new_label_agreement = self.new_label_agreement(self.labels_trained, len(self.prefs))
        self._round_demo = self.add_demo_pairs(self.demo_pairs_now())
        data = LabelPrefix(self.prefs)
        self.labels_trained = len(data)
        fresh = self.reward_trainer.start_round(len(data))
        return lambda: self.reward_trainer.run_round(data, fresh)

    def demo_pairs_now(self) -> int:
        """How many demo pairs a round opened now adds: reward.demo_pairs, or its taper (demo_pairs_end)."""
        rc = self.cfg.reward
        if rc.demo_pairs_end is None:
            return rc.demo_pairs
        return round(linear_schedule(self.env_steps, rc.demo_pairs, rc.demo_pairs_end, rc.demo_pairs_decay_steps))

    def add_demo_pairs(self, n: int) -> dict[str, float]:
        """reward.demo_pairs: ``n`` pairs of (a demo window, a pool segment that starts at the same
        episode step), labelled "the demo is preferred", the demo on a random side (Ibarz et al. 2018
        label demonstrations as preferred to the agent's clips). Their truth is not stored (they stay
        out of the clean ratio, which measures the labeller's labels); the share that the true returns
        agree with is returned for the round's record."""
        if n > 0 and self.demos is None:
            # Raised here, not when the learner is built: a learner built only to load a policy
            # (trend eval on a checkpoint of such a run) has no demos and never trains a round.
            raise ValueError("reward.demo_pairs > 0 needs demonstrations, and this learner has none")
        n = min(n, self.prefs.capacity - len(self.prefs))
        ids = self.pool.ids()
        if n <= 0 or len(ids) == 0:
            return {}
        L = self.cfg.reward.segment_length
        rng = self.demo_rng
        agent = [self.pool.get(int(i)) for i in rng.choice(ids, n, replace=len(ids) < n)]
        which = rng.integers(len(self.demos), size=n)
        demo_first = rng.random(n) < 0.5
        obs = np.empty((n, 2, L, self.obs_dim), np.float32)
        act = np.empty((n, 2, L, self.act_dim), np.float32)
        agree = np.empty(n, bool)
        for j, (seg, d) in enumerate(zip(agent, which, strict=True)):
            d_obs, d_act, d_rew = self.demos.obs[d], self.demos.actions[d], self.demos.rewards[d]
            t0 = min(seg.t0, len(d_act) - L)  # the same phase of the task (a shorter demo: its last window)
            a, b = (0, 1) if demo_first[j] else (1, 0)
            obs[j, a], act[j, a] = d_obs[t0:t0 + L], d_act[t0:t0 + L]
            obs[j, b], act[j, b] = seg.obs[:-1], seg.actions
            agree[j] = float(d_rew[t0:t0 + L].sum()) > seg.true_return
        y = np.where(demo_first, 0.0, 1.0).astype(np.float32)  # y: P[the second is preferred]
        self.prefs.add(obs, act, y, None, demo=True)
        return {"demo_pairs": float(n), "demo_pairs_true": float(agree.mean())}

    def land_reward(self, stats: RoundStats) -> RoundStats:
        """The round's new reward takes over: relabel replay (and demos) with it."""
        self._frozen_reward, self._round_open = None, False
        self.reward_rounds += 1
        n = len(self.replay)
        if self.cfg.sac.reward_pessimism > 0 and n:
            self.member_norm = self.ensemble.member_stats(torch.as_tensor(self.replay.obs[:n], device=self.device),
                                                          torch.as_tensor(self.replay.act[:n], device=self.device))
        self.replay.relabel(self.sac_reward)
        if self.cfg.sac.reward_normalize == "std" and len(self.replay):
            r = self.replay.reward[: len(self.replay)]
            self.reward_norm = (float(r.mean()), max(float(r.std()), 1e-6))
            r[:] = self._normalised(r)
        if self.expert is not None:
            self.expert.relabel(self.policy_reward)
        self.last_round = stats
        return stats

    @torch.no_grad()
    def reward_quality(self, max_segments: int = 400) -> dict[str, float]:
        """How well r_hat ranks the pool's segments by their true return (where the truth is known,
        i.e. the scripted teacher): pairwise accuracy over all segment pairs, the correlation of
        predicted with true segment returns, and r_hat's per-step scale (std). Its own RNG, so it
        never changes a run's course."""
        ids = self.pool.ids()
        if len(ids) < 2:
            return {}
        rng = np.random.default_rng([self.cfg.train.seed, self.reward_rounds, 99])
        ids = rng.choice(ids, min(len(ids), max_segments), replace=False)
        true = np.array([self.pool.get(int(i)).true_return for i in ids])
        obs, act = self.pool.stack(ids)
        pred = self.reward_of(obs.reshape(-1, self.obs_dim), act.reshape(-1, self.act_dim)).reshape(len(ids), -1)
        step_std = float(pred.std())
        acc, corr = ranking_agreement(true, pred.sum(1))
        return {"reward_true_pair_acc": acc, "reward_true_corr": corr, "reward_std": step_std}

    @torch.no_grad()
    def new_label_agreement(self, start: int, stop: int) -> dict[str, float]:
        """r_hat (the ensemble mean, before it trains on them) against labels start..stop: the share
        of decided labels it agrees with, and where the truth is known its agreement with the truth.
        Labels no model has trained on are held out, so a drop shows r_hat failing on where the policy
        now goes, with no ground truth needed (a perfect r_hat agrees with 1 - eps of a noisy
        teacher's labels). Nothing before the first round: there is no r_hat yet."""
        if self.reward_rounds == 0 or stop <= start:
            return {}
        obs = torch.as_tensor(self.prefs.obs[start:stop], device=self.device)
        act = torch.as_tensor(self.prefs.act[start:stop], device=self.device)
        second = (self.ensemble.preference_probs(obs, act).mean(0) > 0.5).cpu().numpy()
        out = {}
        for key, y in (("reward_new_label_acc", self.prefs.y[start:stop]),
                       ("reward_new_true_acc", self.prefs.y_true[start:stop])):
            decided = (y == 0.0) | (y == 1.0)  # ties (0.5) and unknown truths (NaN) say nothing
            if decided.any():
                out[key] = float((second[decided] == (y[decided] == 1.0)).mean())
        return out

    def round_record(self, stats: RoundStats) -> dict[str, float]:
        """The metrics every reward round logs, in `trend train` and in the learner service alike."""
        return {"reward_epochs": stats.epochs, "reward_recent_epochs": stats.recent_epochs,
                "reward_acc": stats.train_acc, "reward_loss": stats.loss,
                "selected_frac": stats.selected_frac, "reward_grad_frac": stats.grad_frac,
                "clean_ratio": stats.clean_ratio,
                "clean_ratio_last_epoch": stats.clean_ratio_last_epoch,
                "labels_total": stats.labels, **self._round_demo,
                **({"demo_pairs_total": self.prefs.n_demo} if self.cfg.reward.demo_pairs else {}),
                **self._new_label_agreement, **self.reward_quality()}

    # ---- policy --------------------------------------------------------------------------
    def pretrain_bc(self, progress=None) -> list[float]:
        if self.demos is None or self.cfg.bc.pretrain_steps == 0:
            return []
        t = self.demos.transitions()
        g = torch.Generator(device=self.device).manual_seed(self.cfg.train.seed)
        bc = self.cfg.bc
        losses = self.sac.pretrain_bc(torch.as_tensor(t["obs"], device=self.device),
                                      torch.as_tensor(t["act"], device=self.device),
                                      bc.pretrain_steps, bc.pretrain_lr, bc.pretrain_batch, g, progress)
        if bc.prior_weight > 0 or (bc.prior_weight_end or 0) > 0 or bc.frozen_prior_weight > 0:
            self.sac.snapshot_prior()
        self.policy_version += 1
        return losses

    def ready_to_update(self) -> bool:
        has_reward = self.reward_rounds > 0 or self.cfg.train.oracle_reward
        return self.env_steps >= self.cfg.sac.seed_steps and has_reward and len(self.replay) > 0

    def steps_taken(self, n: int = 1) -> None:
        """``n`` env steps were taken (by the driver's env or the actors): once learning has started
        each earns updates_per_step SAC updates. Added one step at a time, so a fractional ratio
        accumulates the same way however the steps arrive."""
        if self.learning_from is None and self.cfg.train.oracle_reward and self.env_steps >= self.cfg.sac.seed_steps:
            self.learning_from = self.env_steps
        if self.learning_from is None:
            return
        ratio = self.cfg.sac.updates_per_step
        for _ in range(n):
            self.update_credit += ratio

    def updates_owed(self) -> int:
        """SAC updates owed to the steps taken so far (0 until there is a reward to learn from)."""
        return int(self.update_credit) if self.ready_to_update() and self.update_credit >= 1.0 else 0

    def owed_update(self) -> dict[str, torch.Tensor]:
        """One update the schedule owes (see ``updates_owed``)."""
        self.update_credit -= 1.0
        return self.update()

    def done(self) -> bool:
        """The run's env steps are in and every update they earned is made."""
        return self.env_steps >= self.total_steps and self.updates_owed() == 0

    def demo_share(self) -> float:
        bc = self.cfg.bc
        return expert_fraction(self.env_steps, bc.demo_share_start, bc.demo_share_end, bc.demo_share_decay_steps)

    def lambda_bc(self) -> float:
        """lambda_BC now: the paper's constant, or its linear schedule (bc.lambda_bc_end)."""
        bc = self.cfg.bc
        if bc.lambda_bc_end is None:
            return bc.lambda_bc
        return linear_schedule(self.env_steps, bc.lambda_bc, bc.lambda_bc_end, bc.lambda_decay_steps)

    def prior_weight(self) -> float:
        """The weight of the pull towards the BC-pretrained policy now (bc.prior_weight, 0: off)."""
        bc = self.cfg.bc
        def scheduled(step: int) -> float:
            if bc.prior_weight_end is None:
                return bc.prior_weight
            return linear_schedule(step, bc.prior_weight, bc.prior_weight_end, bc.prior_decay_steps)
        if bc.prior_release_at is None or self.env_steps <= bc.prior_release_at:
            return scheduled(self.env_steps)
        held = scheduled(bc.prior_release_at)
        return linear_schedule(self.env_steps - bc.prior_release_at, held, bc.prior_release_to, bc.prior_release_steps)

    def update(self) -> dict[str, torch.Tensor]:
        """One SAC step; with demos, alpha(t) of the batch is demo data for the BC term."""
        cfg = self.cfg
        bs = cfg.sac.batch_size
        use_bc = self.expert is not None and cfg.bc.lambda_bc > 0
        n_exp = int(round(self.demo_share() * bs)) if use_bc else 0
        rb = self.replay.sample(bs - n_exp, self.rng)
        if n_exp:
            eb = self.expert.sample(n_exp, self.rng)
            critic_np = concat_batches(rb, eb) if cfg.bc.expert_in_critic else rb
            crit, e = to_tensors(critic_np, self.device), to_tensors(eb, self.device)
            actor_obs = crit["obs"][: bs - n_exp]
            info = self.sac.update(crit, actor_obs, e["obs"], e["act"], self.lambda_bc(), cfg.bc.q_normalize,
                                   cfg.bc.q_filter, self.prior_weight(), cfg.bc.q_scale,
                                   cfg.bc.frozen_prior_weight)
        else:
            crit = to_tensors(rb, self.device)
            info = self.sac.update(crit, crit["obs"])
        return info

    def act(self, obs: np.ndarray, deterministic: bool = False, noise: np.ndarray | None = None) -> np.ndarray:
        return self.sac.act(obs, deterministic, noise)

    def policy_weights(self) -> tuple[int, bytes]:
        """(version, serialized actor state_dict) for actors."""
        return self.policy_version, _serialise(self.sac.actor)

    def eval_policy_weights(self) -> bytes:
        """The evaluated policy's serialized state_dict where it is not the acting actor (the averaged
        actor of sac.actor_avg_tau); empty otherwise."""
        return b"" if self.sac.actor_avg is None else _serialise(self.sac.actor_avg)

    def bump_policy_version(self) -> int:
        self.policy_version += 1
        return self.policy_version

    # ---- checkpoint ----------------------------------------------------------------------
    def state_dict(self) -> dict:
        if self._round_open:  # its trainer is half-way through the round
            raise RuntimeError("no checkpoint while a reward round is open")
        return {
            "sac": self.sac.state_dict(), "ensemble": self.ensemble.state_dict(),
            "reward_trainer": self.reward_trainer.state_dict(), "replay": self.replay.state_dict(),
            "pool": self.pool.state_dict(), "prefs": self.prefs.state_dict(),
            "rng": self.rng.bit_generator.state, "demo_rng": self.demo_rng.bit_generator.state,
            "torch_rng": torch.get_rng_state(),
            "counters": {k: getattr(self, k) for k in (
                "env_steps", "reward_rounds", "feedback_used", "queries_asked", "next_query_id",
                "next_round_at", "policy_version", "learning_from", "update_credit", "labels_trained")},
            "reward_norm": self.reward_norm, "member_norm": self.member_norm,
            "pending": dict(self.pending), "late": dict(self.late), "labels_seen": sorted(self.labels_seen),
        }

    def load_state_dict(self, s: dict) -> None:
        self.sac.load_state_dict(s["sac"])
        self.ensemble.load_state_dict(s["ensemble"])
        self.reward_trainer.load_state_dict(s["reward_trainer"])
        self.replay.load_state_dict(s["replay"])
        self.pool.load_state_dict(s["pool"])
        self.prefs.load_state_dict(s["prefs"])
        self.rng.bit_generator.state = s["rng"]
        if "demo_rng" in s:  # older checkpoints: no demo pairs were drawn
            self.demo_rng.bit_generator.state = s["demo_rng"]
        torch.set_rng_state(s["torch_rng"])
        for k, v in s["counters"].items():
            setattr(self, k, v)
        if "labels_trained" not in s["counters"]:  # a checkpoint from before the count: every label so far
            self.labels_trained = len(self.prefs)
        self.pending = dict(s["pending"])
        self.late = dict(s["late"])
        self.labels_seen = set(s["labels_seen"])
        self.reward_norm = tuple(s.get("reward_norm", (0.0, 1.0)))
        norm = s.get("member_norm")
        self.member_norm = None if norm is None else norm.to(self.device)
        if self.learning_from is None and self.reward_rounds > 0:  # a checkpoint from before the ledger
            self.learning_from = self.env_steps


def _serialise(module: torch.nn.Module) -> bytes:
    buf = io.BytesIO()
    torch.save({k: v.detach().cpu() for k, v in module.state_dict().items()}, buf)
    return buf.getvalue()
