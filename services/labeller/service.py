"""The labeller service: stores every query, answers it, stores the label, then publishes it.

Order per query: SQLite commit of the query -> answer -> SQLite commit of the label -> publish.
A restart re-answers stored queries that have no label yet; the ``labels`` queryable serves
every stored label (with its query) since a sequence number, so a restarted learner loses none.
"""

from __future__ import annotations

import queue
import signal
import time
from pathlib import Path

from services.bus import trend_pb2 as pb
from services.bus.codec import MAX_ID, BadMessage, DropCounter, check_count, decode_segment, parse
from services.bus.keys import Keys
from services.bus.session import Inbox, open_session
from services.config import ServiceConfig
from services.labeller.base import LabelError, make_backend
from services.labeller.store import LabelStore, StoredLabel
from trend_core.sinks import Metrics

MAX_REPLY_LABELS = 5000  # per get (labeller.reply_limit, at most this); a learner asks again from the last seq


class LabellerService:
    def __init__(self, cfg: ServiceConfig, run_dir: str | Path, ident: str = "labeller"):
        self.cfg = cfg
        self.ident = ident
        self.keys = Keys(cfg.run)
        db = Path(cfg.labeller.db) if cfg.labeller.db else Path(run_dir) / "labeller" / "labels.sqlite3"
        self.store = LabelStore(db)
        self.drops = DropCounter()  # dropped messages and backend outcomes, by reason
        self.backend = make_backend(cfg.labeller.mode, cfg, db.parent, self.drops)
        self.fallback = None  # the labelling page for queries the VLM gave up on
        if cfg.labeller.mode == "vlm" and cfg.labeller.vlm.human_fallback:
            from services.labeller.human import HumanFallback

            self.fallback = HumanFallback(cfg, db.parent, self.drops)
        self.stop_requested = False
        self.answered = 0
        self.inflight: set[int] = set()
        self.results: queue.Queue = queue.Queue()
        self.pool = None
        if self.backend.asynchronous:
            from concurrent.futures import ThreadPoolExecutor

            self.pool = ThreadPoolExecutor(self.backend.max_concurrency, thread_name_prefix="vlm")
        self.status_path = db.parent / "status.json"
        self.metrics = Metrics(db.parent, cfg.train.sinks, cfg)  # labeller/metrics.jsonl, TensorBoard, ...
        self._last_record: dict | None = None
        self._last_retry = time.time()
        self._last_status = 0.0

    def request_stop(self, *_a) -> None:
        self.stop_requested = True

    def _open(self) -> None:
        s = self.session = open_session(self.cfg.bus)
        self.query_inbox = Inbox(s, self.keys.queries, self.drops)
        self.label_queries: queue.Queue = queue.Queue()
        self.queryable = s.declare_queryable(self.keys.labels, self.label_queries.put)
        self.token = s.liveliness().declare_token(self.keys.alive("labeller", self.ident))
        # Tells whether a label subscriber (a learner) is connected: a label put while none is, right
        # after a restart, would be lost, so it stays unpublished until one is.
        self.label_probe = s.declare_publisher(self.keys.label(0))

    def serve(self, until: float | None = None) -> None:
        self._open()
        signal.signal(signal.SIGTERM, self.request_stop)
        signal.signal(signal.SIGINT, self.request_stop)
        try:
            self.backend.start(self.store)
            if self.fallback is not None:
                self.fallback.start(self.store)
            if not self.backend.external:
                for qid in self.store.pending_queries():  # stored before a crash, never answered
                    self._answer(qid)
            while not self.stop_requested and (until is None or time.time() < until):
                self._serve_label_queries()
                item = self.query_inbox.get(timeout=0.05)
                if item is not None:
                    self._on_query(item[1])
                self._drain_results()
                self._retry_failed()
                self._publish_new()  # labels committed by the HTTP app (human mode), or left by a crash
                if time.time() - self._last_status > 1.0:
                    self.write_status()
        finally:
            if self.pool is not None:
                self.pool.shutdown(wait=True, cancel_futures=True)
                self._drain_results()
            self.write_status()
            self.token.undeclare()
            self.session.close()
            self.backend.close()
            if self.fallback is not None:
                self.fallback.close()
            self.store.close()
            self.metrics.close()

    def _on_query(self, payload: bytes) -> None:
        try:
            q = parse(pb.PreferenceQuery, payload)
            if q.run != self.cfg.run:
                raise BadMessage("wrong_run", q.run)
            if q.task != self.cfg.env.task:
                raise BadMessage("wrong_task", q.task)
            check_count(q.id, "query id", MAX_ID)  # stored as SQLite's signed 64-bit INTEGER
            decode_segment(q.seg0, self.cfg.run)  # validate before storing
            decode_segment(q.seg1, self.cfg.run)
        except BadMessage as e:
            self.drops.add(f"query:{e.reason}")
            return
        self.store.add_query(q.id, q.task, q.round, payload)
        if not self.backend.external:  # human mode: annotators pull queries over HTTP
            self._answer(q.id)

    def _answer(self, qid: int) -> None:
        payload = self.store.query_payload(qid)
        if payload is None or qid in self.inflight:
            return
        q = parse(pb.PreferenceQuery, payload)
        seg0, seg1 = decode_segment(q.seg0, self.cfg.run), decode_segment(q.seg1, self.cfg.run)
        if self.pool is None:
            self._finish(qid, self.backend.label(qid, seg0, seg1))
            return
        try:
            job = self.backend.prepare(qid, seg0, seg1)  # rendering stays on this thread (GL context)
        except ValueError as e:  # it would fail the same way every time: given up at once
            self.drops.add("labeller:unrenderable")
            self.store.mark_failed(qid, f"unrenderable: {e}", max_attempts=1)
            self.drops.add("labeller:exhausted")
            return
        self.inflight.add(qid)
        fut = self.pool.submit(self.backend.run, job)
        fut.add_done_callback(lambda f, qid=qid: self.results.put((qid, f)))

    def _drain_results(self) -> None:
        while True:
            try:
                qid, fut = self.results.get_nowait()
            except queue.Empty:
                return
            self.inflight.discard(qid)
            if fut.cancelled():  # shutting down: the query stays pending, answered after a restart
                continue
            try:
                ans = fut.result()
            except LabelError as e:  # never a label: failed, counted, retried (a bounded number of times)
                self._failed(qid, e.kind, str(e), attempt=e.attempted)
                continue
            except Exception as e:  # noqa: BLE001 (a backend bug must not kill the labeller)
                self._failed(qid, type(e).__name__, f"{type(e).__name__}: {e}")
                continue
            self._finish(qid, ans)

    def _failed(self, qid: int, kind: str, message: str, attempt: bool = True) -> None:
        self.drops.add(f"labeller:failed:{kind}")
        if self.store.mark_failed(qid, message, self.backend.max_attempts, attempt):
            self.drops.add("labeller:exhausted")  # offered to annotators when labeller.vlm.human_fallback is on

    def _retry_failed(self) -> None:
        every = self.backend.retry_failed_after_s
        if every is None or time.time() - self._last_retry < every:
            return
        self._last_retry = time.time()
        for qid in self.store.failed_queries():
            self.store.mark_pending(qid)
            self._answer(qid)

    def _finish(self, qid: int, ans) -> None:
        self.store.add_label(qid, ans.choice, ans.source, ans.annotator, ans.raw)
        self.answered += 1
        self._publish_new()

    def _publish_new(self) -> None:
        """Publish committed labels not yet published (after a crash too: the learner dedupes)."""
        if not self.label_probe.matching_status.matching:
            return
        labels = self.store.unpublished()
        for s in labels:
            self.session.put(self.keys.label(s.query_id), self._label_msg(s).SerializeToString())
        if labels:
            self.store.mark_published([s.seq for s in labels])

    def write_status(self) -> None:
        from trend_core.runfolder import write_json_atomic

        self._last_status = time.time()
        counts, counters = self.store.counts(), self.drops.snapshot()
        status = {"answered": self.answered, "inflight": len(self.inflight), **counts, **self.store.accuracy()}
        per_backend = status.pop("accuracy_by_backend")
        write_json_atomic(self.status_path, {"mode": self.cfg.labeller.mode, "counters": counters, **status,
                                             "accuracy_by_backend": per_backend, "time": time.time()})
        # flat scalars for the sinks: accuracy/<backend> (e.g. accuracy/vlm:gpt-4o@openai)
        record = {**status, **{f"accuracy/{k}": v["accuracy"] for k, v in per_backend.items()},
                  **{f"counter/{k}": v for k, v in counters.items()}}
        if record != self._last_record:  # to the metrics sinks when something changed, against labels stored
            self.metrics.log("labeller", record, step=counts["labels"])
            self._last_record = record

    def _label_msg(self, s: StoredLabel) -> pb.PreferenceLabel:
        return pb.PreferenceLabel(run=self.cfg.run, query_id=s.query_id, choice=s.choice, source=s.source,
                                  annotator=s.annotator, raw=s.raw, seq=s.seq, created=s.created)

    def _serve_label_queries(self) -> None:
        while True:
            try:
                query = self.label_queries.get_nowait()
            except queue.Empty:
                return
            try:
                since = int(query.parameters.get("since") or 0)
                limit = int(query.parameters.get("limit") or self.cfg.labeller.reply_limit)
            except ValueError:
                query.reply_err(b"since and limit must be integers")
                query.drop()
                continue
            limit = max(1, min(limit, self.cfg.labeller.reply_limit, MAX_REPLY_LABELS))
            for s in self.store.labels_since(since, limit):
                rec = pb.LabelRecord(label=self._label_msg(s))
                payload = self.store.query_payload(s.query_id)
                if payload is not None:
                    rec.query.ParseFromString(payload)
                    if rec.query.run != self.cfg.run:  # imported from another run (trend labels import)
                        for m in (rec.query, rec.query.seg0, rec.query.seg1):
                            m.run = self.cfg.run
                query.reply(self.keys.labels, rec.SerializeToString())
            query.reply(self.keys.labels, pb.LabelRecord().SerializeToString())  # end marker: "I answered"
            query.drop()
