"""Durable store of queries and labels (SQLite, WAL, synchronous=FULL).

Everything is written and committed before it is acknowledged or published, so a crash or a
restart loses no label. Labels get a monotonically increasing ``seq`` that learners use to ask
for "everything since N".
"""

from __future__ import annotations

import sqlite3
import threading
import time
from dataclasses import dataclass
from pathlib import Path

SCHEMA = """
CREATE TABLE IF NOT EXISTS queries (
    id        INTEGER PRIMARY KEY,        -- the learner's query id (unique per run)
    task      TEXT NOT NULL,
    round     INTEGER NOT NULL,
    payload   BLOB NOT NULL,              -- the PreferenceQuery message as received
    created   REAL NOT NULL,
    status    TEXT NOT NULL DEFAULT 'pending'   -- pending | labelled | failed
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
"""


@dataclass
class StoredLabel:
    seq: int
    query_id: int
    choice: int
    source: str
    annotator: str
    raw: str
    created: float


class LabelStore:
    def __init__(self, path: str | Path):
        self.path = Path(path)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self._lock = threading.Lock()  # one connection shared by the service loop and HTTP threads
        self._db = sqlite3.connect(self.path, check_same_thread=False, isolation_level=None)
        self._db.execute("PRAGMA journal_mode=WAL")
        self._db.execute("PRAGMA synchronous=FULL")
        self._db.executescript(SCHEMA)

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

    def mark_failed(self, qid: int) -> None:
        with self._lock:
            self._db.execute("UPDATE queries SET status='failed' WHERE id=? AND status='pending'", (qid,))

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
                "queries_failed": q.get("failed", 0), "labels": n}
