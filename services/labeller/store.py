"""Durable store of queries and labels (SQLite, WAL, synchronous=FULL).

Everything is written and committed before it is acknowledged or published, so a crash or a
restart loses no label. Labels get a monotonically increasing ``seq`` that learners use to ask
for "everything since N".
"""

from __future__ import annotations

import secrets
import sqlite3
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

from services.bus import trend_pb2 as pb
from services.bus.codec import true_return

SCHEMA = """
CREATE TABLE IF NOT EXISTS queries (
    id        INTEGER PRIMARY KEY,        -- the learner's query id (unique per run)
    task      TEXT NOT NULL,
    round     INTEGER NOT NULL,
    payload   BLOB NOT NULL,              -- the PreferenceQuery message as received
    created   REAL NOT NULL,
    status    TEXT NOT NULL DEFAULT 'pending',  -- pending | labelled | failed (retried) | exhausted (given up)
    error     TEXT,                             -- why the last attempt failed
    attempts  INTEGER NOT NULL DEFAULT 0        -- failed attempts so far
);
CREATE TABLE IF NOT EXISTS labels (
    seq       INTEGER PRIMARY KEY AUTOINCREMENT,
    query_id  INTEGER NOT NULL UNIQUE REFERENCES queries(id),
    choice    INTEGER NOT NULL,           -- PreferenceLabel.Choice
    source    TEXT NOT NULL,
    annotator TEXT NOT NULL DEFAULT '',
    raw       TEXT NOT NULL DEFAULT '',
    created   REAL NOT NULL
);
CREATE INDEX IF NOT EXISTS queries_status ON queries(status);
CREATE TABLE IF NOT EXISTS leases (
    query_id  INTEGER PRIMARY KEY REFERENCES queries(id),
    annotator TEXT NOT NULL,
    swapped   INTEGER NOT NULL,         -- left/right swapped on the page for this query
    expires   REAL NOT NULL,
    lease_id  TEXT                      -- names this presentation; a submission must quote it
);
CREATE TABLE IF NOT EXISTS imports (      -- runs whose labels were imported (trend labels import)
    run        TEXT PRIMARY KEY,
    provenance TEXT                      -- that run's provenance, JSON, as the file carried it
);
CREATE TABLE IF NOT EXISTS annotations (   -- every human answer, second opinions included
    id        INTEGER PRIMARY KEY AUTOINCREMENT,
    query_id  INTEGER NOT NULL REFERENCES queries(id),
    annotator TEXT NOT NULL,
    choice    INTEGER NOT NULL,
    raw       TEXT NOT NULL,              -- what the annotator pressed (left/right as shown)
    created   REAL NOT NULL,
    lease_id  TEXT,                       -- the presentation it answered
    UNIQUE(query_id, annotator)
);
"""


def true_preference(payload: bytes) -> float | None:
    """1.0 if sigma_1 has the larger ground-truth return in a stored query, 0.0 if sigma_0, None on a tie."""
    q = pb.PreferenceQuery()
    q.ParseFromString(payload)
    r0, r1 = true_return(q.seg0), true_return(q.seg1)
    return None if r0 == r1 else float(r1 > r0)


def backend_of(source: str, annotator: str) -> str:
    """Which backend gave a label: scripted, human, or vlm:<model>@<sdk> (google-genai, openai, ...)."""
    return f"{source}@{annotator}" if source.startswith("vlm:") and annotator else source


@dataclass
class _Tally:
    checked: int = 0
    decided: int = 0  # a preference for one segment, on a pair whose true returns differ
    correct: int = 0
    nopref: int = 0

    def add(self, choice: int, truth: float | None) -> None:
        self.checked += 1
        if choice == pb.PreferenceLabel.NO_PREFERENCE:
            self.nopref += 1
        elif truth is not None:
            self.decided += 1
            self.correct += int(choice == (pb.PreferenceLabel.SECOND if truth else pb.PreferenceLabel.FIRST))

    def summary(self) -> dict:
        return {"labels_checked": self.checked, "accuracy": self.correct / self.decided if self.decided else None,
                "no_preference": self.nopref}


@dataclass
class StoredLabel:
    seq: int
    query_id: int
    choice: int
    source: str
    annotator: str
    raw: str
    created: float


@dataclass
class Lease:
    query_id: int
    lease_id: str
    expires: float
    swapped: bool  # left/right swapped on the page for this presentation


@dataclass
class Submitted:
    query_id: int
    choice: int
    seq: int | None
    idempotent: bool  # a resend of an answer already stored


class Rejected(Exception):
    """An annotation the store refused: ``reason`` is not_found or conflict."""

    def __init__(self, reason: str, message: str):
        super().__init__(message)
        self.reason, self.message = reason, message


def button_choice(button: str, swapped: bool) -> int:
    """The page's button (left / right / equal / skip, as shown) -> PreferenceLabel.Choice, with the
    presentation's left/right swap undone: left shows sigma_0 unless swapped."""
    c = pb.PreferenceLabel
    if button == "equal":
        return c.EQUAL
    if button == "skip":
        return c.NO_PREFERENCE
    if button not in ("left", "right"):
        raise ValueError(f"unknown button {button!r}")
    return c.FIRST if (button == "left") != swapped else c.SECOND


class LabelStore:
    def __init__(self, path: str | Path):
        self.path = Path(path)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self._lock = threading.Lock()  # one connection shared by the service loop and HTTP threads
        self._db = sqlite3.connect(self.path, check_same_thread=False, isolation_level=None)
        self._db.execute("PRAGMA journal_mode=WAL")
        self._db.execute("PRAGMA synchronous=FULL")
        self._db.executescript(SCHEMA)
        self._tally: dict = {"seq": 0, "all": _Tally(), "backends": {}}
        cols = {r[1] for r in self._db.execute("PRAGMA table_info(queries)")}
        if "error" not in cols:  # a store written by an older version
            self._db.execute("ALTER TABLE queries ADD COLUMN error TEXT")
        if "attempts" not in cols:
            self._db.execute("ALTER TABLE queries ADD COLUMN attempts INTEGER NOT NULL DEFAULT 0")
        if "published" not in {r[1] for r in self._db.execute("PRAGMA table_info(labels)")}:
            self._db.execute("ALTER TABLE labels ADD COLUMN published INTEGER NOT NULL DEFAULT 0")
        for table in ("leases", "annotations"):
            if "lease_id" not in {r[1] for r in self._db.execute(f"PRAGMA table_info({table})")}:
                self._db.execute(f"ALTER TABLE {table} ADD COLUMN lease_id TEXT")

    # ---- publishing: a label is committed first, published after (and again after a crash) ----
    def unpublished(self, limit: int = 1000) -> list[StoredLabel]:
        with self._lock:
            rows = self._db.execute("SELECT seq, query_id, choice, source, annotator, raw, created FROM labels "
                                    "WHERE published=0 ORDER BY seq LIMIT ?", (limit,)).fetchall()
        return [StoredLabel(*r) for r in rows]

    def mark_published(self, seqs: list[int]) -> None:
        with self._lock:
            self._db.executemany("UPDATE labels SET published=1 WHERE seq=?", [(s,) for s in seqs])

    def execute(self, sql: str, args: tuple = ()) -> list[tuple]:
        """A read or single-statement write under the store's lock (used by the HTTP app)."""
        with self._lock:
            return self._db.execute(sql, args).fetchall()

    def transaction(self):
        """``with store.transaction() as db:`` — BEGIN IMMEDIATE ... COMMIT under the lock."""
        store = self

        class _Tx:
            def __enter__(self):
                store._lock.acquire()
                store._db.execute("BEGIN IMMEDIATE")
                return store._db

            def __exit__(self, exc_type, exc, tb):
                try:
                    store._db.execute("ROLLBACK" if exc_type else "COMMIT")
                finally:
                    store._lock.release()
                return False

        return _Tx()

    def close(self) -> None:
        with self._lock:
            self._db.close()

    def add_query(self, qid: int, task: str, round_: int, payload: bytes) -> bool:
        """Store a query; False if it was already stored (a resent query is not stored twice)."""
        with self._lock:
            cur = self._db.execute(
                "INSERT OR IGNORE INTO queries(id, task, round, payload, created) VALUES (?,?,?,?,?)",
                (qid, task, round_, payload, time.time()))
            return cur.rowcount == 1

    def query_payload(self, qid: int) -> bytes | None:
        with self._lock:
            row = self._db.execute("SELECT payload FROM queries WHERE id=?", (qid,)).fetchone()
        return row[0] if row else None

    def pending_queries(self, limit: int = 10_000) -> list[int]:
        with self._lock:
            rows = self._db.execute("SELECT id FROM queries WHERE status='pending' ORDER BY id LIMIT ?",
                                    (limit,)).fetchall()
        return [r[0] for r in rows]

    def add_label(self, qid: int, choice: int, source: str, annotator: str = "", raw: str = "") -> StoredLabel:
        """Commit a label (idempotent: a second label for the same query returns the first)."""
        with self._lock:
            self._db.execute("BEGIN IMMEDIATE")
            try:
                row = self._db.execute("SELECT seq, query_id, choice, source, annotator, raw, created FROM labels "
                                       "WHERE query_id=?", (qid,)).fetchone()
                if row is None:
                    now = time.time()
                    cur = self._db.execute(
                        "INSERT INTO labels(query_id, choice, source, annotator, raw, created) VALUES (?,?,?,?,?,?)",
                        (qid, choice, source, annotator, raw, now))
                    self._db.execute("UPDATE queries SET status='labelled' WHERE id=?", (qid,))
                    row = (cur.lastrowid, qid, choice, source, annotator, raw, now)
                self._db.execute("COMMIT")
            except BaseException:
                self._db.execute("ROLLBACK")
                raise
        return StoredLabel(*row)

    def mark_failed(self, qid: int, error: str = "", max_attempts: int | None = None, attempt: bool = True) -> bool:
        """Record a failed attempt; True when it was the last one allowed (the query is then exhausted:
        never retried, never labelled by this backend). ``attempt=False``: nothing was tried (circuit open)."""
        with self._lock:
            self._db.execute("BEGIN IMMEDIATE")
            try:
                row = self._db.execute("SELECT attempts FROM queries WHERE id=? AND status='pending'",
                                       (qid,)).fetchone()
                if row is None:
                    self._db.execute("COMMIT")
                    return False
                n = row[0] + int(attempt)
                gave_up = max_attempts is not None and n >= max_attempts
                self._db.execute("UPDATE queries SET status=?, error=?, attempts=? WHERE id=?",
                                 ("exhausted" if gave_up else "failed", error[:1000], n, qid))
                self._db.execute("COMMIT")
            except BaseException:
                self._db.execute("ROLLBACK")
                raise
        return gave_up

    def mark_pending(self, qid: int) -> None:
        with self._lock:
            self._db.execute("UPDATE queries SET status='pending' WHERE id=? AND status='failed'", (qid,))

    def failed_queries(self) -> list[int]:
        with self._lock:
            return [r[0] for r in self._db.execute("SELECT id FROM queries WHERE status='failed' ORDER BY id")]

    def accuracy(self, limit: int | None = None) -> dict:
        """Agreement of stored labels with the true preference (the segments' ground-truth returns,
        known for simulated queries): the VLM's or a human's label accuracy, over all labels and per
        backend (``backend_of``). Over all labels the tally is kept incrementally (labels never change
        once stored), so the labeller's status can ask every second without re-reading every query."""
        cols = ("SELECT l.seq, l.choice, l.source, l.annotator, q.payload FROM labels l "
                "JOIN queries q ON q.id = l.query_id ")
        if limit:
            sql, args = cols + "ORDER BY l.seq DESC LIMIT ?", (int(limit),)
            tally: dict = {"seq": 0, "all": _Tally(), "backends": {}}
        else:
            tally = self._tally
            sql, args = cols + "WHERE l.seq > ? ORDER BY l.seq", (tally["seq"],)
        with self._lock:
            rows = self._db.execute(sql, args).fetchall()
        for seq, choice, source, annotator, payload in rows:
            tally["seq"] = max(tally["seq"], seq)
            truth = None if choice == pb.PreferenceLabel.NO_PREFERENCE else true_preference(payload)
            for t in (tally["all"], tally["backends"].setdefault(backend_of(source, annotator), _Tally())):
                t.add(choice, truth)
        return {**tally["all"].summary(), "accuracy_by_backend": {k: v.summary() for k, v in
                                                                 sorted(tally["backends"].items())}}

    def labels_since(self, seq: int, limit: int = 100_000) -> list[StoredLabel]:
        with self._lock:
            rows = self._db.execute("SELECT seq, query_id, choice, source, annotator, raw, created FROM labels "
                                    "WHERE seq > ? ORDER BY seq LIMIT ?", (seq, limit)).fetchall()
        return [StoredLabel(*r) for r in rows]

    def counts(self) -> dict[str, int]:
        with self._lock:
            q = dict(self._db.execute("SELECT status, COUNT(*) FROM queries GROUP BY status").fetchall())
            n = self._db.execute("SELECT COUNT(*) FROM labels").fetchone()[0]
        return {"queries_pending": q.get("pending", 0), "queries_labelled": q.get("labelled", 0),
                "queries_failed": q.get("failed", 0), "queries_exhausted": q.get("exhausted", 0), "labels": n}

    # ---- the human API: leases, annotations, statistics (the HTTP handlers only map results to HTTP) ----
    def lease_next(self, who: str, task: str, offer: tuple[str, ...], lease_s: float, draw_swap: Callable[[], bool],
                   second_opinion: Callable[[int], bool] | None = None) -> tuple[Lease, dict[str, int]] | None:
        """This annotator's current lease, else a new one on the oldest unlabelled query in ``offer``
        statuses nobody holds, else (``second_opinion`` says which) a labelled query with one annotation
        that is not theirs; None when there is nothing. Returns the lease and the annotator's progress."""
        now = time.time()
        slots = ",".join("?" * len(offer))
        with self.transaction() as db:
            row = db.execute("SELECT query_id, lease_id, expires, swapped FROM leases WHERE annotator=? AND expires>? "
                             "ORDER BY query_id LIMIT 1", (who, now)).fetchone()
            if row is not None and row[1] is None:  # a lease written before leases had ids
                row = (row[0], secrets.token_hex(16), row[2], row[3])
                db.execute("UPDATE leases SET lease_id=? WHERE query_id=?", (row[1], row[0]))
            if row is None:
                cand = db.execute(
                    "SELECT q.id FROM queries q LEFT JOIN labels l ON l.query_id=q.id "
                    "LEFT JOIN leases s ON s.query_id=q.id AND s.expires>? "
                    f"WHERE q.task=? AND l.seq IS NULL AND s.query_id IS NULL AND q.status IN ({slots}) "
                    "ORDER BY q.id LIMIT 1", (now, task, *offer)).fetchone()
                if cand is None and second_opinion is not None:  # for agreement statistics
                    for (qid,) in db.execute(
                            "SELECT q.id FROM queries q JOIN labels l ON l.query_id=q.id "
                            "LEFT JOIN leases s ON s.query_id=q.id AND s.expires>? WHERE s.query_id IS NULL AND "
                            "(SELECT COUNT(*) FROM annotations a WHERE a.query_id=q.id)=1 AND NOT EXISTS "
                            "(SELECT 1 FROM annotations a WHERE a.query_id=q.id AND a.annotator=?) ORDER BY q.id",
                            (now, who)).fetchall():
                        if second_opinion(qid):
                            cand = (qid,)
                            break
                if cand is None:
                    return None
                # A fresh lease id per presentation: a page still showing an older one cannot answer for it.
                row = (cand[0], secrets.token_hex(16), now + lease_s, int(draw_swap()))
                db.execute("INSERT OR REPLACE INTO leases(query_id, annotator, swapped, expires, lease_id) "
                           "VALUES (?,?,?,?,?)", (row[0], who, row[3], row[2], row[1]))
            mine = db.execute("SELECT COUNT(*) FROM annotations WHERE annotator=?", (who,)).fetchone()[0]
            pending = db.execute("SELECT COUNT(*) FROM queries q LEFT JOIN labels l ON l.query_id=q.id "
                                 "WHERE l.seq IS NULL").fetchone()[0]
        return Lease(row[0], row[1], row[2], bool(row[3])), {"labelled_by_you": mine, "pending": pending}

    @staticmethod
    def _own_lease(db, qid: int | None, lease_id: str, who: str) -> Lease | None:
        """This annotator's lease with this id, if it still exists. A lease is replaced (new id) when
        someone leases the query again, and deleted when answered."""
        sql = "SELECT query_id, lease_id, expires, swapped FROM leases WHERE lease_id=? AND annotator=?"
        row = db.execute(sql + ("" if qid is None else " AND query_id=?"),
                         (lease_id, who) if qid is None else (lease_id, who, qid)).fetchone()
        return Lease(row[0], row[1], row[2], bool(row[3])) if row else None

    def own_lease(self, qid: int | None, lease_id: str, who: str) -> Lease | None:
        with self._lock:
            return self._own_lease(self._db, qid, lease_id, who)

    def renew_lease(self, lease_id: str, who: str, lease_s: float) -> Lease | None:
        with self.transaction() as db:
            lease = self._own_lease(db, None, lease_id, who)
            if lease is None:
                return None
            lease.expires = time.time() + lease_s
            db.execute("UPDATE leases SET expires=? WHERE lease_id=?", (lease.expires, lease_id))
        return lease

    def shown_swapped(self, qid: int, who: str) -> bool:
        """Whether this annotator's current lease of the query shows it swapped (no lease: not swapped)."""
        with self._lock:
            r = self._db.execute("SELECT swapped FROM leases WHERE query_id=? AND annotator=?", (qid, who)).fetchone()
        return bool(r and r[0])

    def submit_annotation(self, qid: int, who: str, lease_id: str, button: str, second_opinion: bool) -> Submitted:
        """Commit an annotator's button for the presentation ``lease_id`` showed: an annotation and,
        if the query has none yet, its label. The same button for the same lease again is a resend.
        Raises Rejected("not_found" | "conflict", why)."""
        now = time.time()
        with self.transaction() as db:
            if db.execute("SELECT 1 FROM queries WHERE id=?", (qid,)).fetchone() is None:
                raise Rejected("not_found", "no such query")
            mine = db.execute("SELECT choice, raw, lease_id FROM annotations WHERE query_id=? AND annotator=?",
                              (qid, who)).fetchone()
            if mine is not None:
                if mine[2] != lease_id or mine[1] != button:
                    raise Rejected("conflict", "you already labelled this query differently")
                seq = db.execute("SELECT seq FROM labels WHERE query_id=?", (qid,)).fetchone()
                return Submitted(qid, mine[0], seq[0] if seq else None, True)
            lease = self._own_lease(db, qid, lease_id, who)
            if lease is None:
                # Never read with someone else's presentation: the lease named is gone or not this annotator's.
                other = db.execute("SELECT annotator, expires FROM leases WHERE query_id=?", (qid,)).fetchone()
                raise Rejected("conflict", "another annotator holds this query" if other and other[0] != who
                               and other[1] > now else "this lease is no longer yours (it expired and the query "
                               "was leased again, or it was answered)")
            choice = button_choice(button, lease.swapped)
            label = db.execute("SELECT seq FROM labels WHERE query_id=?", (qid,)).fetchone()
            if label is not None and not second_opinion:
                raise Rejected("conflict", "this query is already labelled")
            db.execute("INSERT INTO annotations(query_id, annotator, choice, raw, created, lease_id) "
                       "VALUES (?,?,?,?,?,?)", (qid, who, choice, button, now, lease_id))
            if label is None:
                cur = db.execute("INSERT INTO labels(query_id, choice, source, annotator, raw, created) "
                                 "VALUES (?,?,?,?,?,?)", (qid, choice, "human", who, button, now))
                db.execute("UPDATE queries SET status='labelled' WHERE id=?", (qid,))
                seq = cur.lastrowid
            else:
                seq = label[0]
            db.execute("DELETE FROM leases WHERE query_id=?", (qid,))
        return Submitted(qid, choice, seq, False)

    def annotator_stats(self) -> dict:
        """Per annotator: answers, skips and accuracy against the true preference; answers in the last
        hour; agreement between two annotators of one query (skips left out)."""
        nopref, first, second = pb.PreferenceLabel.NO_PREFERENCE, pb.PreferenceLabel.FIRST, pb.PreferenceLabel.SECOND
        with self._lock:
            db = self._db
            per = {name: {"labels": n, "skipped": skipped} for name, n, skipped in db.execute(
                "SELECT annotator, COUNT(*), SUM(choice=?) FROM annotations GROUP BY annotator", (nopref,))}
            hour = db.execute("SELECT COUNT(*) FROM annotations WHERE created>?", (time.time() - 3600,)).fetchone()[0]
            pairs = db.execute("SELECT a.choice, b.choice FROM annotations a JOIN annotations b ON "
                               "a.query_id=b.query_id AND a.id<b.id WHERE a.choice!=? AND b.choice!=?",
                               (nopref, nopref)).fetchall()
            skipped = db.execute("SELECT COUNT(*) FROM labels WHERE choice=?", (nopref,)).fetchone()[0]
            answers = db.execute("SELECT a.annotator, a.choice, q.payload FROM annotations a JOIN queries q ON "
                                 "q.id=a.query_id WHERE a.choice IN (?, ?)", (first, second)).fetchall()
        for name, choice, payload in answers:
            truth = true_preference(payload)
            if truth is not None:
                d = per[name]
                d["checked"] = d.get("checked", 0) + 1
                d["correct"] = d.get("correct", 0) + int((choice == second) == (truth == 1.0))
        for d in per.values():
            d["accuracy"] = d.pop("correct", 0) / d["checked"] if d.get("checked") else None
        return {"per_annotator": per, "labels_last_hour": hour, "skipped": skipped,
                "agreement": sum(a == b for a, b in pairs) / len(pairs) if pairs else None,
                "agreement_pairs": len(pairs)}

    # ---- export / import (services/labeller/dataset.py) ----
    def export_rows(self) -> list[dict]:
        """Every stored query in id order, with its label and its annotations."""
        with self._lock:
            db = self._db
            queries = db.execute("SELECT id, payload, status, attempts, error FROM queries ORDER BY id").fetchall()
            labels = {r[0]: r[1:] for r in db.execute(
                "SELECT query_id, seq, choice, source, annotator, raw, created FROM labels")}
            notes: dict[int, list[dict]] = {}
            for qid, choice, who, raw, created, lease in db.execute(
                    "SELECT query_id, choice, annotator, raw, created, lease_id FROM annotations ORDER BY id"):
                notes.setdefault(qid, []).append({"choice": choice, "source": "human", "annotator": who, "raw": raw,
                                                  "created": created, "lease_id": lease})
        out = []
        for qid, payload, status, attempts, error in queries:
            lab = labels.get(qid)
            out.append({"payload": payload, "status": status, "attempts": attempts, "error": error,
                        "label": None if lab is None else dict(zip(("seq", "choice", "source", "annotator", "raw",
                                                                     "created"), lab, strict=True)),
                        "annotations": notes.get(qid, [])})
        return out

    def imported_provenance(self) -> dict[str, str | None]:
        with self._lock:
            return dict(self._db.execute("SELECT run, provenance FROM imports").fetchall())

    def import_rows(self, rows: list[dict]) -> None:
        """Seed an empty store (a new run) with exported rows; one transaction, all or nothing."""
        now = time.time()
        with self.transaction() as db:
            if db.execute("SELECT COUNT(*) FROM queries").fetchone()[0]:
                raise ValueError(f"{self.path} already holds queries: import seeds a new run's store only")
            for r in rows:
                db.execute("INSERT INTO queries(id, task, round, payload, created, status, error, attempts) "
                           "VALUES (?,?,?,?,?,?,?,?)", (r["query_id"], r["task"], r["round"], r["payload"], now,
                                                       r["status"], r["error"], r["attempts"]))
                lab = r["label"]
                if lab is not None:
                    db.execute("INSERT INTO labels(seq, query_id, choice, source, annotator, raw, created) "
                               "VALUES (?,?,?,?,?,?,?)", (lab["seq"], r["query_id"], lab["choice"], lab["source"],
                                                          lab["annotator"], lab["raw"], lab["created"]))
                for a in r["annotations"]:
                    db.execute("INSERT INTO annotations(query_id, annotator, choice, raw, created, lease_id) "
                               "VALUES (?,?,?,?,?,?)", (r["query_id"], a["annotator"], a["choice"], a["raw"],
                                                        a["created"], a["lease_id"]))
                db.execute("INSERT OR IGNORE INTO imports(run, provenance) VALUES (?,?)", (r["run"], r["provenance"]))
