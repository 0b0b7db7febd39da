"""The learner service: a thin shell that feeds one ``trend_core`` TrendLearner from the bus.

Loop (single thread; Zenoh callbacks only enqueue):
  drain segments -> learner.add_segment          drain labels -> learner.add_labels
  reward round: publish queries, collect labels until all arrive or the timeout, then train
  SAC updates while updates < ratio * (env steps beyond the seed steps)
  publish weights every ``publish_every`` updates; publish env-step credits (rate limiter)
  checkpoint periodically and on shutdown; status file and metrics in the run folder
"""

from __future__ import annotations

import math
import queue
import signal
import time
from pathlib import Path

import numpy as np

from services.bus import trend_pb2 as pb
from services.bus.codec import NO_PREFERENCE, BadMessage, DropCounter, decode_segment, encode_segment, label_to_y, parse
from services.bus.keys import Keys
from services.bus.session import Inbox, open_session
from services.config import ServiceConfig
from services.learner.recovery import LabelFetcher, Recovery
from trend_core.demos import load_demos
from trend_core.envs import task_spec
from trend_core.learner import TrendLearner, resolve_device
from trend_core.runfolder import RunFolder, write_json_atomic
from trend_core.sac import as_floats


class LearnerService:
    def __init__(self, cfg: ServiceConfig, run_dir: str | Path, total_steps: int | None = None):
        self.cfg = cfg
        self.keys = Keys(cfg.run)
        self.run = RunFolder(run_dir, cfg)  # cfg: train.sinks
        self.total_steps = total_steps if total_steps is not None else cfg.train.total_steps
        if cfg.train.torch_threads:
            import torch

            torch.set_num_threads(cfg.train.torch_threads)
        spec = task_spec(cfg.env.task)  # MetaWorldEnv checks its spaces against these sizes
        self.obs_dim, self.act_dim = spec.obs_dim, spec.act_dim
        self.learner = TrendLearner(cfg, self.obs_dim, self.act_dim, load_demos(cfg), resolve_device(cfg.train.device))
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
        self.round_deadline: float | None = None
        self.round_retry_at = 0.0
        self.labellers: set[str] = set()
        self.round_labels = 0
        self.eval_buffer: dict[int, list[tuple[float, bool, int]]] = {}
        self.last_publish_update = -1
        self.stop_requested = False
        self.done = False
        self.incarnation = int(time.time() * 1000)
        self._ups_window: list[tuple[float, int]] = []
        self.status: dict = {}

    # ---- lifecycle ---------------------------------------------------------------------
    def _open(self) -> None:
        s = self.session = open_session(self.cfg.bus)
        k = self.keys
        self.seg_inbox = Inbox(s, k.segments, self.drops, maxsize=20_000)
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
        finally:
            try:
                path = self.checkpoint()
                self.control_pub.put(self._control(stop=self.done).SerializeToString())
                self._write_status(final=True, checkpoint=str(path))
            finally:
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
        self.run.log("checkpoint", env_steps=self.learner.env_steps, path=str(path), labels=len(self.learner.prefs))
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
            self.round_deadline = time.time() + self.cfg.learner.label_timeout_s
            self.round_started = time.time()
            self.round_labels = 0
        self.run.log("resume", env_steps=self.learner.env_steps, checkpoint=str(path), labels=len(self.learner.prefs))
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
                        self.learner.add_labels({qid: y})
                continue
            self.recovery.recovered += n
            if page.records:
                self.label_seq = max(self.label_seq, self.recovery.cursor, *(r.label.seq for r in page.records))
            if self.recovery.on_page(page):
                self.label_seq = max(self.label_seq, self.live_seq)
                self.run.log("recovered", env_steps=self.learner.env_steps, recovered_labels=self.recovery.recovered,
                             labels=len(self.learner.prefs), label_seq=self.label_seq,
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
                if qid in self.learner.pending:
                    self.round_labels += 1
                return self.learner.add_labels({qid: y})
            if known:
                self.evicted["labels"] += 1
            if not rec.HasField("query") or qid in self.learner.labels_seen:
                return self.learner.add_labels({qid: y}) if known else 0
            q = rec.query
            seg0 = decode_segment(q.seg0, self.cfg.run, self.obs_dim, self.act_dim)
            seg1 = decode_segment(q.seg1, self.cfg.run, self.obs_dim, self.act_dim)
            if known and qid in self.learner.pending:
                self.round_labels += 1
            used = int(self.learner.add_recovered_label(qid, seg0, seg1, y))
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
            if now - self.last_ckpt > lc.checkpoint_every_s:
                self.checkpoint()
            if self.learner.env_steps >= self.total_steps and self.round_deadline is None and not self._owed():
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
        for _key, payload in self.seg_inbox.drain(200):
            try:
                m = parse(pb.Segment, payload)
                seg = decode_segment(m, self.cfg.run, self.obs_dim, self.act_dim, task=self.cfg.env.task,
                                     physics=False)
                if seg.length > self.cfg.reward.segment_length:
                    raise BadMessage("bad_shape", f"segment of {seg.length} steps")
            except BadMessage as e:
                self.drops.add(f"segment:{e.reason}")
                continue
            a = seg.actor
            self.last_seq[a] = int(m.seq)
            self.received[a] = self.received.get(a, 0) + seg.length
            self.live_actors.add(a)
            seg.policy_version = int(m.policy_version)
            self.learner.add_segment(seg)
            self.episode_returns[a] = self.episode_returns.get(a, 0.0) + seg.true_return
            self.episode_success[a] = self.episode_success.get(a, False) or bool(seg.successes.any())
            if m.episode_end:
                self.run.log("train", env_steps=self.learner.env_steps, actor=a, episode=int(m.episode),
                             updates=self.learner.sac.updates, labels=len(self.learner.prefs),
                             episode_return=self.episode_returns.pop(a),
                             episode_success=float(self.episode_success.pop(a)),
                             **as_floats(getattr(self, "last_info", {})))
            first, _ = self.seg_versions.get(a, (seg.policy_version, 0))
            self.seg_versions[a] = (first, seg.policy_version)
            if self._round_due():  # open the round at the env step it is due, as `trend train` does
                break

    def _round_due(self) -> bool:
        return (self.round_deadline is None and self.learner.round_due() and bool(self.labellers)
                and time.time() >= self.round_retry_at)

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
            if self.learner.add_labels({qid: y}) or y < 0:
                self.round_labels += 1

    def _drain_evals(self) -> None:
        for _key, payload in self.eval_inbox.drain():
            try:
                ev = parse(pb.EvalReport, payload)
                if ev.run != self.cfg.run:
                    raise BadMessage("wrong_run", ev.run)
                if not math.isfinite(ev.episode_return):
                    raise BadMessage("non_finite", "episode_return")
            except BadMessage as e:
                self.drops.add(f"eval:{e.reason}")
                continue
            buf = self.eval_buffer.setdefault(int(ev.policy_env_steps), [])
            buf.append((ev.episode_return, ev.success, int(ev.policy_version)))
            if len(buf) >= self.cfg.train.eval_episodes:
                rets = [b[0] for b in buf]
                succ = [float(b[1]) for b in buf]
                self.run.log("eval", env_steps=int(ev.policy_env_steps), success_rate=float(np.mean(succ)),
                             mean_return=float(np.mean(rets)), policy_version=buf[-1][2], episodes=len(buf))
                self.last_eval = {"env_steps": int(ev.policy_env_steps), "success_rate": float(np.mean(succ))}
                del self.eval_buffer[int(ev.policy_env_steps)]

    def _answer_policy_queries(self) -> None:
        while True:
            try:
                q = self.policy_queries.get_nowait()
            except queue.Empty:
                return
            if self._snapshot is not None:
                q.reply(self.keys.policy, self._snapshot)
            q.drop()

    def _owed(self) -> bool:
        """Updates still owed to the data already received (keeps the ratio exact at the end)."""
        return self.learner.ready_to_update() and self.learner.sac.updates < self._target_updates()

    def _target_updates(self) -> int:
        beyond = max(0, sum(self.received.values()) - self.cfg.sac.seed_steps)
        return int(self.cfg.sac.updates_per_step * beyond)

    def _updates(self, max_updates: int) -> bool:
        lrn = self.learner
        if not lrn.ready_to_update() or self.round_deadline is not None:
            return False
        n = 0
        while n < max_updates and lrn.sac.updates < self._target_updates():
            self.last_info = lrn.update()
            n += 1
            if lrn.sac.updates - max(self.last_publish_update, 0) >= self.cfg.learner.publish_every:
                lrn.bump_policy_version()
                self._publish_policy()
        if n:
            self._ups_window.append((time.time(), lrn.sac.updates))
            self._ups_window = self._ups_window[-50:]
        return n > 0

    def _publish_policy(self) -> None:
        version, weights = self.learner.policy_weights()
        snap = pb.PolicySnapshot(run=self.cfg.run, version=version, env_steps=self.learner.env_steps,
                                 weights=weights, task=self.cfg.env.task)
        self._snapshot = snap.SerializeToString()
        self.policy_pub.put(self._snapshot)
        self.last_publish_update = self.learner.sac.updates
        self.run.log("policy", env_steps=self.learner.env_steps, version=version, updates=self.learner.sac.updates)

    def _control(self, stop: bool = False) -> pb.Control:
        """Env-step credits: actors together may hold seed + updates/ratio + slack steps."""
        cfg = self.cfg
        total = sum(self.received.values())
        if self.learner.ready_to_update() or total < cfg.sac.seed_steps:
            allowed = cfg.sac.seed_steps + int(self.learner.sac.updates / cfg.sac.updates_per_step)
        else:
            allowed = cfg.sac.seed_steps  # waiting for the first reward round
        allowed = min(allowed + cfg.learner.credit_slack, self.total_steps)
        excess = max(0, allowed - total)
        actors = sorted(self.live_actors) or sorted(self.received)
        # Whole segments: an actor waits for a full segment's credit before starting one.
        h = cfg.reward.segment_length
        share = math.ceil(excess / max(1, len(actors)) / h) * h if excess > 0 else 0
        granted = {a: self.received.get(a, 0) + share for a in actors}
        return pb.Control(run=cfg.run, granted_steps=granted, stop=stop, learner_env_steps=self.learner.env_steps,
                          received_steps=dict(self.received), incarnation=self.incarnation)

    def _reward_round(self) -> None:
        lrn = self.learner
        now = time.time()
        if self.round_deadline is None:
            # Queries published while no labeller listens would be lost: wait for one to be alive.
            if not self._round_due():
                return
            queries = lrn.make_queries()
            for q in queries:
                msg = pb.PreferenceQuery(run=self.cfg.run, id=q.query_id, task=self.cfg.env.task, round=q.round,
                                         created=now)
                for seg, field in ((lrn.pool.get(q.seg0), msg.seg0), (lrn.pool.get(q.seg1), msg.seg1)):
                    encode_segment(seg, self.cfg.run, self.cfg.env.task, out=field)
                self.session.put(self.keys.query(q.query_id), msg.SerializeToString())
            self.round_deadline = now + self.cfg.learner.label_timeout_s
            self.round_started = now
            self.round_asked_at = lrn.env_steps
            self.round_labels = 0
            return
        if lrn.pending and now < self.round_deadline:
            return
        abandoned = lrn.abandon_pending()
        self.round_deadline = None
        labels_new = self.round_labels
        if len(lrn.prefs) == 0:
            # Nothing to learn from yet, and nothing can be updated without a reward model: ask
            # again soon (actors are held at the seed steps meanwhile) rather than after num_interact.
            self.round_retry_at = now + 1.0
            self.run.log("reward_skipped", env_steps=lrn.env_steps, abandoned=abandoned)
            return
        stats = lrn.train_reward()
        self.run.log("reward", env_steps=lrn.env_steps, asked_at=getattr(self, "round_asked_at", None),
                     round=lrn.reward_rounds, labels_new=labels_new,
                     abandoned=abandoned, wait_s=now - self.round_started, reward_epochs=stats.epochs,
                     reward_acc=stats.train_acc, reward_loss=stats.loss, selected_frac=stats.selected_frac,
                     clean_ratio=stats.clean_ratio, clean_ratio_last_epoch=stats.clean_ratio_last_epoch,
                     labels_total=len(lrn.prefs), **lrn.reward_quality())

    # ---- status ------------------------------------------------------------------------
    def _write_status(self, final: bool = False, **extra) -> None:
        w = self._ups_window
        ups = (w[-1][1] - w[0][1]) / (w[-1][0] - w[0][0]) if len(w) > 1 and w[-1][0] > w[0][0] else 0.0
        lrn = self.learner
        self.status = {
            "env_steps": lrn.env_steps, "updates": lrn.sac.updates, "updates_per_s": round(ups, 1),
            "labels": len(lrn.prefs), "reward_rounds": lrn.reward_rounds, "policy_version": lrn.policy_version,
            "success_rate": getattr(self, "last_eval", {}).get("success_rate"),
            "actors": sorted(self.live_actors), "received": dict(self.received), "dropped": self.drops.snapshot(),
            "segment_versions": {a: list(v) for a, v in self.seg_versions.items()},
            "label_seq": self.label_seq, "recovering": self.recovery.active,
            "labels_evicted": self.evicted["labels"], "labels_evicted_used": self.evicted["used"],
            "final": final, "done": self.done, "time": time.time(), **extra,
        }
        write_json_atomic(self.run.path / "status.json", self.status)
