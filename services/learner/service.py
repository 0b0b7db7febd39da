"""The learner service: a thin shell that feeds one ``trend_core`` TrendLearner from the bus.

Loop (single thread; Zenoh callbacks only enqueue):
  drain segments -> learner.steps_taken, add_segment     drain labels -> learner.add_labels
  reward round when learner.round_due(): publish queries; the round waiter (rounds.py) says when to
  train: sync (scripted) when all labels are in or the timeout, async (vlm, human) as labels come;
  the round trains on a thread of its own (learner.reward_training) and lands when it is done
  SAC updates while learner.updates_owed() (the same schedule `trend train` follows)
  publish weights every ``publish_every`` updates; env-step credits (credits.py, the rate limiter)
  checkpoint periodically and on shutdown; status file and metrics in the run folder; at the end the
  final policy is evaluated here, on the env `trend train` evaluates on
"""

from __future__ import annotations

import collections
import concurrent.futures
import math
import queue
import signal
import time
from pathlib import Path

from services.bus import trend_pb2 as pb
from services.bus.codec import (
    DECODE_BATCH,
    NO_PREFERENCE,
    BadMessage,
    DropCounter,
    SegmentHeader,
    check_count,
    decode_segment,
    decode_segments,
    encode_segment,
    label_to_y,
    parse,
    resolve_segment_check,
)
from services.bus.keys import Keys
from services.bus.session import Inbox, open_session
from services.config import ServiceConfig
from services.heap import keep_freed_heap
from services.learner.credits import CreditLimiter
from services.learner.evals import EvalAggregator
from services.learner.recovery import LabelFetcher, Recovery
from services.learner.rounds import RoundMode, RoundWaiter, trains_in_background
from trend_core.demos import load_demos
from trend_core.envs import task_spec
from trend_core.evaluation import evaluate, scheduled_eval_env, summary
from trend_core.learner import TrendLearner, resolve_device
from trend_core.runfolder import RunFolder, write_json_atomic
from trend_core.sac import as_floats
from trend_core.segments import Segment


class LearnerService:
    def __init__(self, cfg: ServiceConfig, run_dir: str | Path, total_steps: int | None = None):
        self.cfg = cfg
        self.keys = Keys(cfg.run)
        self.run = RunFolder(run_dir, cfg)  # cfg: train.sinks
        # learner.segment_check: the scan is built now, not on the first segment
        self.native_segment_check = resolve_segment_check(cfg.learner.segment_check)
        self.total_steps = total_steps if total_steps is not None else cfg.train.total_steps
        if cfg.train.torch_threads:
            import torch

            torch.set_num_threads(cfg.train.torch_threads)
        spec = task_spec(cfg.env.task)  # MetaWorldEnv checks its spaces against these sizes
        self.obs_dim, self.act_dim = spec.obs_dim, spec.act_dim
        self.learner = TrendLearner(cfg, self.obs_dim, self.act_dim, load_demos(cfg), resolve_device(cfg.train.device))
        self.learner.total_steps = self.total_steps
        lc = cfg.learner
        self.limiter = CreditLimiter(cfg.sac.seed_steps, cfg.sac.updates_per_step, lc.credit_slack, self.total_steps,
                                     cfg.reward.segment_length)
        self.waiter = RoundWaiter(round_mode(cfg), lc.label_timeout_s, lc.retrain_labels, lc.retrain_after_s)
        self.evals = EvalAggregator(cfg.train.eval_episodes)
        self.last_eval: dict = {}
        self.last_info: dict = {}
        self.drops = DropCounter()
        self.received: dict[str, int] = {}  # env steps from each actor's current incarnation
        self.last_seq: dict[str, int] = {}
        self.live_actors: set[str] = set()
        self.episode_returns: dict[str, float] = {}
        self.episode_success: dict[str, bool] = {}
        self.seg_versions: dict[str, tuple[int, int]] = {}  # actor -> (first, latest) policy version seen
        # Every label with a seq up to label_seq is held (the cursor a resume asks "since"); while a
        # recovery pages, live labels only raise live_seq, so a checkpoint never skips unfetched ones.
        self.label_seq = 0
        self.live_seq = 0
        self.recovery = Recovery()
        self.evicted = {"labels": 0, "used": 0}  # labels that came after their segments left the pool
        self.awaiting: dict[int, tuple[int, float]] = {}  # query id -> (seq, y): evicted, stored query asked for
        self.labellers: set[str] = set()
        self.abandoned = 0  # queries a round stopped waiting for (their labels are still used)
        self.last_publish_update = -1
        self.stop_requested = False
        self.done = False
        self.incarnation = int(time.time() * 1000)
        self._ups_window: list[tuple[float, int]] = []
        # Wall time spent in SAC updates, and when the first one ran: the share of the learner's time
        # that goes to learning once it may learn (the rest is the bus, reward rounds, checkpoints).
        self._update_s = 0.0
        self._learning_since: float | None = None
        # A reward round training on its own thread: (future, what its record says, when it started).
        self._round_job: tuple[concurrent.futures.Future, dict, float] | None = None
        self._round_pool = concurrent.futures.ThreadPoolExecutor(1, thread_name_prefix="reward-round")
        self.status: dict = {}

    # ---- lifecycle ---------------------------------------------------------------------
    def _open(self) -> None:
        keep_freed_heap()  # the batched segment check's blocks stay in the heap (services/heap.py)
        s = self.session = open_session(self.cfg.bus)
        k = self.keys
        self.seg_inbox = Inbox(s, k.segments, self.drops, maxsize=20_000)
        self.seg_backlog: collections.deque[tuple[str, bytes]] = collections.deque()
        self.seg_ready: collections.deque[tuple[pb.Segment | SegmentHeader | None, Segment | BadMessage]] = (
            collections.deque())
        self.label_inbox = Inbox(s, k.label_stream, self.drops)
        self.eval_inbox = Inbox(s, k.evals, self.drops)
        self.events: queue.Queue = queue.Queue()
        self.alive_sub = s.liveliness().declare_subscriber(
            k.alive_all, lambda sample: self.events.put(("alive", str(sample.key_expr), str(sample.kind))),
            history=True)
        self.policy_queries: queue.Queue = queue.Queue()
        self.policy_queryable = s.declare_queryable(k.policy, self.policy_queries.put)
        self.policy_pub = s.declare_publisher(k.policy)
        self.control_pub = s.declare_publisher(k.control)
        self.query_pub = s.declare_publisher(f"{k.root}/query/**")
        self.token = s.liveliness().declare_token(k.alive("learner", "learner"))
        self.fetcher = LabelFetcher(s, k.labels)
        self._snapshot: bytes | None = None

    def _close(self) -> None:
        for h in (self.seg_inbox, self.label_inbox, self.eval_inbox):
            h.close()
        self.token.undeclare()
        self.session.close()

    def request_stop(self, *_args) -> None:
        self.stop_requested = True

    def serve(self) -> dict:
        """Run until total_steps env steps (or a stop request); returns the final status."""
        self._open()
        signal.signal(signal.SIGTERM, self.request_stop)
        signal.signal(signal.SIGINT, self.request_stop)
        try:
            resumed = self._resume()
            if not resumed:
                self.run.clear()
                self.run.write_config(self.cfg)
                # A learner killed before its first checkpoint still gets the labels already paid for.
                self.recovery.start(self.label_seq)
                losses = self.learner.pretrain_bc()
                if losses:
                    self.run.log("bc_pretrain", env_steps=0, steps=len(losses), first_loss=losses[0],
                                 final_loss=losses[-1])
            self.learner.next_query_id = max(self.learner.next_query_id, int(time.time() * 1000) << 20)
            if self.learner.policy_version > 0 or resumed:
                self._publish_policy()
            self._loop()
            if self.done:
                self._final_eval()
        finally:
            try:
                self._land_round(wait=True)  # a stop lets the round in training finish: it checkpoints
                path = self.checkpoint()
                self.control_pub.put(self._control(stop=self.done).SerializeToString())
                self._write_status(final=True, checkpoint=str(path))
            finally:
                self._round_pool.shutdown(wait=True)
                self._close()  # an open Zenoh session can hang the interpreter's exit
        return self.status

    # ---- checkpoint / resume -----------------------------------------------------------
    def state_dict(self) -> dict:
        return {"learner": self.learner.state_dict(),
                # an evicted label still waiting for its stored query is asked for again after a resume
                "service": {"label_seq": min([self.label_seq] + [seq - 1 for seq, _ in self.awaiting.values()]),
                            "received": dict(self.received),
                            "last_seq": dict(self.last_seq), "evicted": dict(self.evicted)},
                "config": self.cfg.model_dump()}

    def checkpoint(self) -> Path:
        self.last_ckpt = time.time()
        path = self.run.save_checkpoint(self.state_dict(), self.learner.env_steps, self.cfg.train.checkpoint_keep)
        self.run.log("checkpoint", env_steps=self.learner.env_steps, path=str(path), labels=self.learner.prefs.labels,
                     policy_version=self.learner.policy_version)
        return path

    def _resume(self) -> bool:
        self.last_ckpt = time.time()
        path = self.run.latest_checkpoint()
        if path is None:
            return False
        s = RunFolder.load_checkpoint(path)
        self.learner.load_state_dict(s["learner"])
        svc = s["service"]
        self.label_seq, self.received, self.last_seq = svc["label_seq"], svc["received"], svc["last_seq"]
        self.evicted = dict(svc.get("evicted", self.evicted))
        self.live_seq = self.label_seq
        self.run.truncate_metrics_after(self.learner.env_steps)
        # Labels stored since the checkpoint come in the background, page by page, as soon as the
        # labeller answers (it may be down or still starting); SAC does not wait for them.
        self.recovery.start(self.label_seq)
        if self.learner.pending:  # a round was open at the checkpoint: give its labels time to come
            self.waiter.open(time.time(), self.learner.env_steps, len(self.learner.pending))
        self.run.log("resume", env_steps=self.learner.env_steps, checkpoint=str(path), labels=self.learner.prefs.labels)
        return True

    # ---- stored labels: recovery and evicted segments ------------------------------------
    def _segments_gone(self, qid: int) -> bool:
        q = self.learner.pending.get(qid) or self.learner.late.get(qid)
        pool = self.learner.pool.segments
        return q is not None and (q.seg0 not in pool or q.seg1 not in pool)

    def _drain_fetches(self) -> None:
        self.recovery.poll(self.fetcher)
        for page in self.fetcher.done():
            if page.bad:
                self.drops.add("label_record:undecodable", page.bad)
            n = sum(self._on_label_record(rec) for rec in page.records)
            if page.tag == "evicted":
                if not page.answered:  # the labeller did not answer (yet): ask again
                    self._ask_evicted(page.since)
                    continue
                for qid, (seq, y) in list(self.awaiting.items()):
                    if seq == page.since + 1:  # answered without it: the segments are gone for good
                        del self.awaiting[qid]
                        self.evicted["labels"] += 1
                        self._add_label(qid, y)
                continue
            self.recovery.recovered += n
            if page.records:
                self.label_seq = max(self.label_seq, self.recovery.cursor, *(r.label.seq for r in page.records))
            if self.recovery.on_page(page):
                self.label_seq = max(self.label_seq, self.live_seq)
                self.run.log("recovered", env_steps=self.learner.env_steps, recovered_labels=self.recovery.recovered,
                             labels=self.learner.prefs.labels, label_seq=self.label_seq,
                             wait_s=time.time() - self.recovery.started, attempts=self.recovery.attempts)

    def _ask_evicted(self, since: int) -> None:
        self.fetcher.ask(since, "evicted", limit=1)

    def _on_label_record(self, rec: pb.LabelRecord) -> int:
        """One stored label (with its query, when the labeller still has it); how many pairs it added."""
        try:
            lab = rec.label
            if lab.run != self.cfg.run:
                raise BadMessage("wrong_run", lab.run)
            y = label_to_y(lab)
            qid = lab.query_id
            self.awaiting.pop(qid, None)
            known = qid in self.learner.pending or qid in self.learner.late
            if known and not (y != NO_PREFERENCE and self._segments_gone(qid)):
                return self._add_label(qid, y)
            if known:
                self.evicted["labels"] += 1
            if not rec.HasField("query") or qid in self.learner.labels_seen:
                return self._add_label(qid, y) if known else 0
            q = rec.query
            seg0 = decode_segment(q.seg0, self.cfg.run, self.obs_dim, self.act_dim)
            seg1 = decode_segment(q.seg1, self.cfg.run, self.obs_dim, self.act_dim)
            used = int(self.learner.add_recovered_label(qid, seg0, seg1, y))
            if used:
                self.waiter.label(time.time())
            if known:
                self.evicted["used"] += used
            return used
        except BadMessage as e:
            self.drops.add(f"label_record:{e.reason}")
            return 0

    # ---- the loop ----------------------------------------------------------------------
    def _loop(self) -> None:
        lc = self.cfg.learner
        last_control = last_status = 0.0
        while not self.stop_requested:
            self._drain_events()
            self._drain_segments()
            self._drain_labels()
            self._drain_fetches()
            self._drain_evals()
            self._answer_policy_queries()
            self._reward_round()
            did = self._updates(max_updates=20)
            now = time.time()
            if now - last_control > 0.05:
                self.control_pub.put(self._control().SerializeToString())
                last_control = now
            if now - last_status > lc.status_every_s:
                self._write_status()
                last_status = now
            if now - self.last_ckpt > lc.checkpoint_every_s and self._round_job is None:
                self.checkpoint()  # (a round in training: right after it lands)
            if not self.waiter.blocks_updates() and self.learner.done() and self._round_job is None:
                self.done = True
                break
            if not did:
                time.sleep(0.002)

    def _drain_events(self) -> None:
        while True:
            try:
                _, key, kind = self.events.get_nowait()
            except queue.Empty:
                return
            parsed = self.keys.parse_alive(key)
            if parsed is None or parsed[0] not in ("explore", "eval", "labeller"):
                continue
            role, ident = parsed
            group = self.labellers if role == "labeller" else self.live_actors if role == "explore" else None
            if "PUT" in kind:
                if group is not None:
                    group.add(ident)
                if role == "labeller":  # a (re)started labeller: fetch what we may have missed meanwhile
                    self.recovery.start(self.label_seq)
                self.run.log("joined", env_steps=self.learner.env_steps, role=role, id=ident)
            else:
                if group is not None:
                    group.discard(ident)
                self.run.log("left", env_steps=self.learner.env_steps, role=role, id=ident)

    def _drain_segments(self) -> None:
        # Taken off the inbox in batches; what a due round interrupts stays in the backlog for the
        # next pass (after the round opens), never dropped.
        if not self.seg_backlog and not self.seg_ready:
            self.seg_backlog.extend(self.seg_inbox.drain(200))
        while self.seg_ready or self.seg_backlog:
            if not self.seg_ready:  # checked a few at a time (one float check each, not one per segment)
                payloads = [self.seg_backlog.popleft()[1] for _ in range(min(DECODE_BATCH, len(self.seg_backlog)))]
                self.seg_ready.extend(decode_segments(payloads, self.cfg.run, self.obs_dim, self.act_dim,
                                                      task=self.cfg.env.task, native=self.native_segment_check))
            m, seg = self.seg_ready.popleft()
            if not isinstance(seg, BadMessage) and seg.length > self.cfg.reward.segment_length:
                seg = BadMessage("bad_shape", f"segment of {seg.length} steps")
            if isinstance(seg, BadMessage):
                self.drops.add(f"segment:{seg.reason}")
                continue
            a = seg.actor
            self.last_seq[a] = int(m.seq)
            self.received[a] = self.received.get(a, 0) + seg.length
            self.live_actors.add(a)
            seg.policy_version = int(m.policy_version)
            # As in `trend train`: a segment's steps were taken before its boundary, so they earn
            # updates by the schedule's state at the previous one.
            self.learner.steps_taken(seg.length)
            self.learner.add_segment(seg)
            self.episode_returns[a] = self.episode_returns.get(a, 0.0) + seg.true_return
            self.episode_success[a] = self.episode_success.get(a, False) or bool(seg.successes.any())
            if m.episode_end:
                self.run.log("train", env_steps=self.learner.env_steps, actor=a, episode=int(m.episode),
                             updates=self.learner.sac.updates, labels=self.learner.prefs.labels,
                             episode_return=self.episode_returns.pop(a),
                             episode_success=float(self.episode_success.pop(a)),
                             **as_floats(self.last_info))
            first, _ = self.seg_versions.get(a, (seg.policy_version, 0))
            self.seg_versions[a] = (first, seg.policy_version)
            if self._round_due():  # open the round at the env step it is due, as `trend train` does
                break

    def _round_due(self) -> bool:
        # Queries published while no labeller listens would be lost: wait for one to be alive.
        return (bool(self.labellers) and self._round_job is None and self.waiter.may_open(time.time())
                and self.learner.round_due(while_pending=self.waiter.mode == "async"))

    def _add_label(self, qid: int, y: float) -> int:
        n = self.learner.add_labels({qid: y})
        if n:
            self.waiter.label(time.time())
        return n

    def _drain_labels(self) -> None:
        for _key, payload in self.label_inbox.drain():
            try:
                lab = parse(pb.PreferenceLabel, payload)
                if lab.run != self.cfg.run:
                    raise BadMessage("wrong_run", lab.run)
                y = label_to_y(lab)
            except BadMessage as e:
                self.drops.add(f"label:{e.reason}")
                continue
            self.live_seq = max(self.live_seq, lab.seq)
            if not self.recovery.active:
                if lab.seq > self.label_seq + 1:  # labels in between never reached us: fetch them
                    self.recovery.start(self.label_seq)
                else:
                    self.label_seq = max(self.label_seq, lab.seq)
            qid = lab.query_id
            if y != NO_PREFERENCE and self._segments_gone(qid):
                # Its segments left the pool: the labeller's stored query still carries them.
                if qid not in self.awaiting:
                    self.awaiting[qid] = (lab.seq, y)
                    self._ask_evicted(lab.seq - 1)
                continue
            self._add_label(qid, y)

    def _drain_evals(self) -> None:
        for _key, payload in self.eval_inbox.drain():
            try:
                ev = parse(pb.EvalReport, payload)
                if ev.run != self.cfg.run:
                    raise BadMessage("wrong_run", ev.run)
                if not math.isfinite(ev.episode_return):
                    raise BadMessage("non_finite", "episode_return")
                check_count(ev.policy_env_steps, "policy_env_steps")
                check_count(ev.policy_version, "policy_version")
            except BadMessage as e:
                self.drops.add(f"eval:{e.reason}")
                continue
            rec = self.evals.add(int(ev.policy_env_steps), ev.episode_return, ev.success, int(ev.policy_version))
            if rec is not None:
                self.run.log("eval", **rec)
                self.last_eval = rec

    def _answer_policy_queries(self) -> None:
        while True:
            try:
                q = self.policy_queries.get_nowait()
            except queue.Empty:
                return
            if self._snapshot is not None:
                q.reply(self.keys.policy, self._snapshot)
            q.drop()

    def _updates(self, max_updates: int) -> bool:
        lrn = self.learner
        if self.waiter.blocks_updates():
            return False
        n = 0
        t0 = time.perf_counter()
        while n < max_updates and lrn.updates_owed():
            self.last_info = lrn.owed_update()
            n += 1
            if lrn.sac.updates - max(self.last_publish_update, 0) >= self.cfg.learner.publish_every:
                lrn.bump_policy_version()
                self._publish_policy()
        if n:
            self._update_s += time.perf_counter() - t0
            if self._learning_since is None:
                self._learning_since = time.time()
            self._ups_window.append((time.time(), lrn.sac.updates))
            self._ups_window = self._ups_window[-50:]
        return n > 0

    def _publish_policy(self) -> None:
        version, weights = self.learner.policy_weights()
        snap = pb.PolicySnapshot(run=self.cfg.run, version=version, env_steps=self.learner.env_steps,
                                 weights=weights, task=self.cfg.env.task, incarnation=self.incarnation,
                                 eval_weights=self.learner.eval_policy_weights())
        self._snapshot = snap.SerializeToString()
        self.policy_pub.put(self._snapshot)
        self.last_publish_update = self.learner.sac.updates
        self.run.log("policy", env_steps=self.learner.env_steps, version=version, updates=self.learner.sac.updates)

    def _control(self, stop: bool = False) -> pb.Control:
        lrn = self.learner
        actors = sorted(self.live_actors) or sorted(self.received)
        granted = self.limiter.grants(self.received, actors, lrn.sac.updates, lrn.ready_to_update(), lrn.learning_from)
        return pb.Control(run=self.cfg.run, granted_steps=granted, stop=stop, learner_env_steps=lrn.env_steps,
                          received_steps=dict(self.received), incarnation=self.incarnation)

    def _reward_round(self) -> None:
        lrn, w = self.learner, self.waiter
        now = time.time()
        if self._round_job is not None:
            self._land_round(wait=False)
            return
        if self._round_due():
            abandoned = lrn.abandon_pending()  # async: the last round's unanswered queries stay welcome
            asked_at = lrn.env_steps
            queries = lrn.make_queries()
            for q in queries:
                msg = pb.PreferenceQuery(run=self.cfg.run, id=q.query_id, task=self.cfg.env.task, round=q.round,
                                         created=now)
                for seg, field in ((lrn.pool.get(q.seg0), msg.seg0), (lrn.pool.get(q.seg1), msg.seg1)):
                    encode_segment(seg, self.cfg.run, self.cfg.env.task, out=field)
                self.session.put(self.keys.query(q.query_id), msg.SerializeToString())
            w.open(now, asked_at, len(queries))
            self.abandoned += abandoned
            return
        pending = len(lrn.pending)
        if not w.should_train(now, pending):
            return
        abandoned = lrn.abandon_pending() if w.mode == "sync" else 0
        self.abandoned += abandoned
        if lrn.prefs.labels == 0:
            # Nothing to learn from yet, and nothing can be updated without a reward model: ask
            # again soon (actors are held at the seed steps meanwhile) rather than after query.interval_steps.
            lrn.retry_round()
            w.skipped(now)
            self.run.log("reward_skipped", env_steps=lrn.env_steps, abandoned=abandoned)
            return
        background = trains_in_background(self.cfg.learner.reward_training, w.mode, lrn.reward_rounds == 0)
        train = lrn.start_reward(background=background)
        record = {"abandoned": abandoned, "started_at": lrn.env_steps, **w.trained(now, len(lrn.pending))}
        t0 = time.perf_counter()
        if background:
            self._round_job = (self._round_pool.submit(train), record, t0)
            return
        done: concurrent.futures.Future = concurrent.futures.Future()
        done.set_result(train())
        self._round_job = (done, record, t0)
        self._land_round(wait=True)

    def _land_round(self, wait: bool) -> None:
        """The round in training takes over once it is done (``wait``: block until then)."""
        if self._round_job is None or not (wait or self._round_job[0].done()):
            return
        future, record, t0 = self._round_job
        stats = future.result()  # a round that failed fails the learner, as an inline one would
        train_s = time.perf_counter() - t0
        self._round_job = None
        lrn = self.learner
        lrn.land_reward(stats)
        self.run.log("reward", env_steps=lrn.env_steps, round=lrn.reward_rounds, late_waiting=len(lrn.late),
                     train_s=train_s, **record, **lrn.round_record(stats))

    def _final_eval(self) -> None:
        """The final policy, on the env and episodes `trend train` evaluates it on: in-process, so a
        run ends with its final success whether or not an eval actor runs (compose may start none)
        and without waiting for one to pick up the last snapshot."""
        env = scheduled_eval_env(self.cfg)
        try:
            res = summary(evaluate(self.learner, env, self.cfg.train.eval_episodes))
        finally:
            env.close()
        self.last_eval = {"env_steps": self.learner.env_steps, **res}
        self.run.log("eval", env_steps=self.learner.env_steps, final=True, source="learner",
                     policy_version=self.learner.policy_version, episodes=self.cfg.train.eval_episodes, **res)

    # ---- status ------------------------------------------------------------------------
    def _write_status(self, final: bool = False, **extra) -> None:
        w = self._ups_window
        ups = (w[-1][1] - w[0][1]) / (w[-1][0] - w[0][0]) if len(w) > 1 and w[-1][0] > w[0][0] else 0.0
        lrn = self.learner
        since = self._learning_since
        frac = min(1.0, self._update_s / (time.time() - since)) if since and time.time() > since else None
        self.status = {
            "env_steps": lrn.env_steps, "updates": lrn.sac.updates, "updates_per_s": round(ups, 1),
            "update_time_frac": None if frac is None else round(frac, 3),
            "labels": lrn.prefs.labels, "reward_rounds": lrn.reward_rounds, "policy_version": lrn.policy_version,
            "success_rate": self.last_eval.get("success_rate"),
            "actors": sorted(self.live_actors), "received": dict(self.received), "dropped": self.drops.snapshot(),
            "segment_versions": {a: list(v) for a, v in self.seg_versions.items()},
            "label_seq": self.label_seq, "recovering": self.recovery.active,
            "labels_evicted": self.evicted["labels"], "labels_evicted_used": self.evicted["used"],
            "rounds_mode": self.waiter.mode, "reward_training": self._round_job is not None,
            "queries_pending": len(lrn.pending), "queries_late": len(lrn.late),
            "queries_abandoned": self.abandoned, "labels_untrained": self.waiter.new_labels,
            "final": final, "done": self.done, "time": time.time(), **extra,
        }
        write_json_atomic(self.run.path / "status.json", self.status)


def round_mode(cfg: ServiceConfig) -> RoundMode:
    """``learner.rounds``; auto: lockstep rounds for the scripted labeller (as `trend train`), rounds
    that never stop SAC or the actors for people and VLMs."""
    mode = cfg.learner.rounds
    if mode == "auto":
        return "sync" if cfg.labeller.mode == "scripted" else "async"
    return mode
