"""Fetching stored labels from the labeller's ``labels`` queryable without blocking the learner's loop.

A resumed learner must get every label stored since its checkpoint, however many there are (the
labeller answers at most ``labeller.reply_limit`` a time) and however late the labeller comes up:
SAC goes on meanwhile. Replies arrive on Zenoh's threads and are only queued here; the learner's
loop drains finished requests as ``Page`` objects and does the work.
"""

from __future__ import annotations

import itertools
import queue
import time
from dataclasses import dataclass, field

import zenoh

from services.bus import trend_pb2 as pb
from services.bus.codec import BadMessage, parse


@dataclass
class Page:
    tag: str  # what the request was for: "recover" or "evicted"
    since: int
    records: list[pb.LabelRecord] = field(default_factory=list)  # labels only, the end marker left out
    answered: bool = False  # the labeller's end marker came: it answered in full
    bad: int = 0  # replies that did not parse


class LabelFetcher:
    def __init__(self, session: zenoh.Session, key: str, timeout_s: float = 5.0):
        self.session, self.key, self.timeout_s = session, key, timeout_s
        self._events: queue.Queue = queue.Queue()
        self._open: dict[int, tuple[Page, list[bytes]]] = {}
        self._ids = itertools.count()

    def ask(self, since: int, tag: str, limit: int | None = None) -> None:
        rid = next(self._ids)
        self._open[rid] = (Page(tag, since), [])
        selector = f"{self.key}?since={since}" + (f";limit={limit}" if limit else "")

        def on_reply(reply: zenoh.Reply, rid: int = rid) -> None:  # Zenoh's thread: only enqueue bytes
            if reply.ok is not None:
                self._events.put((rid, reply.ok.payload.to_bytes()))

        # Consolidation off: every reply has the same key, and Zenoh's default would keep only one.
        self.session.get(selector, zenoh.handlers.Callback(on_reply, lambda rid=rid: self._events.put((rid, None))),
                         timeout=self.timeout_s, consolidation=zenoh.ConsolidationMode.NONE)

    def done(self) -> list[Page]:
        """Requests that finished since the last call (answered, or timed out with no answer)."""
        out = []
        while True:
            try:
                rid, payload = self._events.get_nowait()
            except queue.Empty:
                return out
            page, raw = self._open[rid]
            if payload is not None:
                raw.append(payload)
                continue
            del self._open[rid]
            for b in raw:
                try:
                    rec = parse(pb.LabelRecord, b)
                except BadMessage:
                    page.bad += 1
                    continue
                if rec.HasField("label"):
                    page.records.append(rec)
                else:
                    page.answered = True
            out.append(page)


class Recovery:
    """Pages from ``since`` until the labeller answers with an empty page; retries while it does not answer."""

    def __init__(self, retry_s: float = 2.0):
        self.retry_s = retry_s
        self.active = False
        self.cursor = 0
        self.inflight = False
        self.retry_at = 0.0
        self.recovered = 0  # labels that entered the dataset during this recovery
        self.started = 0.0
        self.attempts = 0

    def start(self, since: int) -> bool:
        """Begin (False if one is already under way: it reaches the end anyway)."""
        if self.active:
            return False
        self.active, self.cursor, self.recovered, self.attempts = True, since, 0, 0
        self.started, self.retry_at = time.time(), 0.0
        return True

    def poll(self, fetcher: LabelFetcher) -> None:
        if self.active and not self.inflight and time.time() >= self.retry_at:
            fetcher.ask(self.cursor, "recover")
            self.inflight = True
            self.attempts += 1

    def on_page(self, page: Page) -> bool:
        """Advance past a finished page; True when the recovery is complete."""
        self.inflight = False
        if not page.answered:  # the labeller is down or still starting: ask again later, SAC goes on
            self.retry_at = time.time() + self.retry_s
            return False
        if page.records:
            self.cursor = max(self.cursor, max(r.label.seq for r in page.records))
            return False  # ask again from the last seq seen, at once
        self.active = False
        return True
