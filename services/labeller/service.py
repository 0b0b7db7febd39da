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
from services.bus.codec import BadMessage, DropCounter, decode_segment, parse
from services.bus.keys import Keys
from services.bus.session import Inbox, open_session
from services.config import ServiceConfig
from services.labeller.backends import ScriptedBackend
from services.labeller.store import LabelStore, StoredLabel

MAX_REPLY_LABELS = 5000  # per get; a learner asks again with the last seq it saw


def make_backend(cfg: ServiceConfig):
    mode = cfg.labeller.mode
    if mode == "scripted":
        return ScriptedBackend(cfg.teacher)
    raise NotImplementedError(f"labeller mode {mode!r} is not available in this build")


class LabellerService:
    def __init__(self, cfg: ServiceConfig, run_dir: str | Path, ident: str = "labeller"):
        self.cfg = cfg
        self.ident = ident
        self.keys = Keys(cfg.run)
        db = Path(cfg.labeller.db) if cfg.labeller.db else Path(run_dir) / "labeller" / "labels.sqlite3"
        self.store = LabelStore(db)
        self.backend = make_backend(cfg)
        self.drops = DropCounter()
        self.stop_requested = False
        self.answered = 0

    def request_stop(self, *_a) -> None:
        self.stop_requested = True

    def _open(self) -> None:
        s = self.session = open_session(self.cfg.bus)
        self.query_inbox = Inbox(s, self.keys.queries, self.drops)
        self.label_queries: queue.Queue = queue.Queue()
        self.queryable = s.declare_queryable(self.keys.labels, self.label_queries.put)
        self.token = s.liveliness().declare_token(self.keys.alive("labeller", self.ident))

    def serve(self, until: float | None = None) -> None:
        self._open()
        signal.signal(signal.SIGTERM, self.request_stop)
        signal.signal(signal.SIGINT, self.request_stop)
        try:
            for qid in self.store.pending_queries():  # stored before a crash, never answered
                self._answer(qid)
            while not self.stop_requested and (until is None or time.time() < until):
                self._serve_label_queries()
                item = self.query_inbox.get(timeout=0.05)
                if item is not None:
                    self._on_query(item[1])
        finally:
            self.token.undeclare()
            self.session.close()
            self.store.close()

    def _on_query(self, payload: bytes) -> None:
        try:
            q = parse(pb.PreferenceQuery, payload)
            if q.run != self.cfg.run:
                raise BadMessage("wrong_run", q.run)
            if q.task != self.cfg.env.task:
                raise BadMessage("wrong_task", q.task)
            decode_segment(q.seg0, self.cfg.run)  # validate before storing
            decode_segment(q.seg1, self.cfg.run)
        except BadMessage as e:
            self.drops.add(f"query:{e.reason}")
            return
        self.store.add_query(q.id, q.task, q.round, payload)
        self._answer(q.id)

    def _answer(self, qid: int) -> None:
        payload = self.store.query_payload(qid)
        if payload is None:
            return
        q = parse(pb.PreferenceQuery, payload)
        ans = self.backend.label(qid, decode_segment(q.seg0, self.cfg.run), decode_segment(q.seg1, self.cfg.run))
        stored = self.store.add_label(qid, ans.choice, ans.source, ans.annotator, ans.raw)
        self.session.put(self.keys.label(qid), self._label_msg(stored).SerializeToString())
        self.answered += 1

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
            except ValueError:
                query.reply_err(b"since must be an integer")
                query.drop()
                continue
            for s in self.store.labels_since(since, MAX_REPLY_LABELS):
                rec = pb.LabelRecord(label=self._label_msg(s))
                payload = self.store.query_payload(s.query_id)
                if payload is not None:
                    rec.query.ParseFromString(payload)
                query.reply(self.keys.labels, rec.SerializeToString())
            query.reply(self.keys.labels, pb.LabelRecord().SerializeToString())  # end marker: "I answered"
            query.drop()
