"""Human labelling: a FastAPI app inside the labeller, served by uvicorn.

Annotators pull a query (a lease, so two people never hold the same one), watch both clips,
and submit left / right / equal / skip. Every label is committed to SQLite before the 2xx; the
labeller's loop then publishes it over Zenoh like any other label.
"""

from __future__ import annotations

import hmac
import random
import secrets
import threading
import time
import zlib
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path
from typing import Literal

from fastapi import Depends, FastAPI, HTTPException, Query, Request
from fastapi import Path as PathParam
from fastapi.responses import FileResponse, HTMLResponse, JSONResponse, Response
from pydantic import BaseModel, ConfigDict, Field

from services.bus import trend_pb2 as pb
from services.bus.codec import decode_segment
from services.labeller.store import true_preference
from trend_core.envs import task_spec

STATIC = Path(__file__).parent / "static"
FIRST, SECOND, EQUAL, NOPREF = (pb.PreferenceLabel.FIRST, pb.PreferenceLabel.SECOND, pb.PreferenceLabel.EQUAL,
                                pb.PreferenceLabel.NO_PREFERENCE)


def load_tokens(tokens: dict[str, str], tokens_file: str | None) -> dict[str, str]:
    """token -> annotator name, from config and from a file of 'name:token' lines."""
    out = {tok: name for name, tok in tokens.items()}
    if tokens_file:
        for line in Path(tokens_file).read_text().splitlines():
            line = line.strip()
            if line and not line.startswith("#"):
                name, sep, tok = line.partition(":")
                if not sep or not name or not tok:
                    raise ValueError(f"{tokens_file}: lines must be 'name:token', got {line!r}")
                out[tok.strip()] = name.strip()
    return out


LEASE_ID = r"^[0-9a-f]{32}$"


class LabelIn(BaseModel):
    model_config = ConfigDict(extra="forbid")
    choice: Literal["left", "right", "equal", "skip"]
    # The lease the page was shown (from /api/next): left/right mean what that lease's clips showed.
    lease_id: str = Field(pattern=LEASE_ID)


class ClipRenderer:
    """Renders a segment to an H.264 MP4 (every browser plays it) once, cached on disk. One worker
    thread owns the GL context; HTTP threads wait on it."""

    def __init__(self, task: str, clip_dir: Path, size: int, fps: int):
        self.task, self.dir, self.size, self.fps = task, clip_dir, size, fps
        self.dir.mkdir(parents=True, exist_ok=True)
        self.pool = ThreadPoolExecutor(1, thread_name_prefix="render")
        self._renderer = None

    def path(self, qid: int, which: int) -> Path:
        return self.dir / f"{int(qid)}_{int(which)}.mp4"  # ints only: no path from user input

    def clip(self, qid: int, which: int, payload: bytes) -> Path:
        path = self.path(qid, which)
        if not path.exists():
            self.pool.submit(self._render, qid, which, payload).result(timeout=120)
        return path

    def _render(self, qid: int, which: int, payload: bytes) -> None:
        from services.labeller.render import SegmentRenderer, encode_mp4

        path = self.path(qid, which)
        if path.exists():
            return
        if self._renderer is None:
            self._renderer = SegmentRenderer(self.task, self.size, self.size)
        q = pb.PreferenceQuery()
        q.ParseFromString(payload)
        seg = decode_segment(q.seg1 if which else q.seg0, q.run)
        encode_mp4(self._renderer.frames(seg), path, self.fps)  # the encoder `trend eval --video` uses too

    def close(self) -> None:
        self.pool.shutdown(wait=True)


def build_app(store, cfg, offer: tuple[str, ...] = ("pending",)) -> FastAPI:
    """``offer``: the query statuses handed to annotators (a VLM labeller's fallback offers only the
    queries it gave up on)."""
    hc = cfg.labeller.human
    offer_sql = ",".join("?" * len(offer))
    tokens = load_tokens(hc.tokens, hc.tokens_file)
    task = cfg.env.task
    clips = ClipRenderer(task, store.path.parent / "clips", hc.clip_size, hc.clip_fps)
    rng = random.Random(hc.shuffle_seed)  # None: OS entropy; a seed makes tests' presentations repeatable
    lock = threading.Lock()
    app = FastAPI(title="TREND labelling", version="1",
                  description="Preference labelling for TREND: lease a query, watch both clips, answer.")
    app.state.clips = clips

    @app.middleware("http")
    async def limit_body(request: Request, call_next):
        length = request.headers.get("content-length")
        if length is not None and (not length.isdigit() or int(length) > hc.max_body_bytes):
            return JSONResponse({"detail": f"request body over {hc.max_body_bytes} bytes"}, status_code=413)
        if request.method in ("POST", "PUT", "PATCH") and length is None:
            body = await request.body()
            if len(body) > hc.max_body_bytes:
                return JSONResponse({"detail": f"request body over {hc.max_body_bytes} bytes"}, status_code=413)
        return await call_next(request)

    def annotator(request: Request) -> str:
        auth = request.headers.get("authorization", "")
        scheme, _, token = auth.partition(" ")
        if not auth or scheme.lower() != "bearer" or not token:
            raise HTTPException(401, "missing bearer token", headers={"WWW-Authenticate": "Bearer"})
        for known, name in tokens.items():
            if hmac.compare_digest(known.encode(), token.strip().encode()):
                return name
        raise HTTPException(403, "unknown token")

    def overlap_query(qid: int) -> bool:
        return (zlib.crc32(str(qid).encode()) % 1000) < hc.overlap * 1000

    @app.get("/", response_class=HTMLResponse, include_in_schema=False)
    def page() -> HTMLResponse:
        return HTMLResponse((STATIC / "index.html").read_text())

    @app.get("/api/health", summary="Liveness and queue size (no token needed)")
    def health() -> dict:
        return {"status": "ok", "task": task, **store.counts()}

    def presentation(qid: int, lease_id: str) -> dict:
        return {"lease_id": lease_id, "left_clip": f"/api/queries/{qid}/clip/left?lease={lease_id}",
                "right_clip": f"/api/queries/{qid}/clip/right?lease={lease_id}"}

    @app.get("/api/next", summary="Lease the next query for this annotator",
             responses={204: {"description": "nothing to label right now"}})
    def next_query(who: str = Depends(annotator)):
        now = time.time()
        with lock, store.transaction() as db:
            row = db.execute("SELECT query_id, lease_id, expires FROM leases WHERE annotator=? AND expires>? "
                             "ORDER BY query_id LIMIT 1", (who, now)).fetchone()
            if row is not None and row[1] is None:  # a lease written before leases had ids
                row = (row[0], secrets.token_hex(16), row[2])
                db.execute("UPDATE leases SET lease_id=? WHERE query_id=?", (row[1], row[0]))
            if row is None:
                cand = db.execute(
                    "SELECT q.id FROM queries q LEFT JOIN labels l ON l.query_id=q.id "
                    "LEFT JOIN leases s ON s.query_id=q.id AND s.expires>? "
                    "WHERE q.task=? AND l.seq IS NULL AND s.query_id IS NULL AND q.status IN (" + offer_sql + ") "
                    "ORDER BY q.id LIMIT 1", (now, task, *offer)).fetchone()
                if cand is None and hc.overlap > 0:  # a second opinion, for agreement statistics
                    for (qid,) in db.execute(
                            "SELECT q.id FROM queries q JOIN labels l ON l.query_id=q.id "
                            "LEFT JOIN leases s ON s.query_id=q.id AND s.expires>? WHERE s.query_id IS NULL AND "
                            "(SELECT COUNT(*) FROM annotations a WHERE a.query_id=q.id)=1 AND NOT EXISTS "
                            "(SELECT 1 FROM annotations a WHERE a.query_id=q.id AND a.annotator=?) ORDER BY q.id",
                            (now, who)).fetchall():
                        if overlap_query(qid):
                            cand = (qid,)
                            break
                if cand is None:
                    return Response(status_code=204)
                # A fresh lease id per presentation: a page still showing an older one cannot answer for it.
                row = (cand[0], secrets.token_hex(16), now + hc.lease_s)
                db.execute("INSERT OR REPLACE INTO leases(query_id, annotator, swapped, expires, lease_id) "
                           "VALUES (?,?,?,?,?)", (row[0], who, int(rng.random() < 0.5), row[2], row[1]))
            mine = db.execute("SELECT COUNT(*) FROM annotations WHERE annotator=?", (who,)).fetchone()[0]
            pending = db.execute("SELECT COUNT(*) FROM queries q LEFT JOIN labels l ON l.query_id=q.id "
                                 "WHERE l.seq IS NULL").fetchone()[0]
        qid = row[0]
        return {"query_id": qid, "task": task, "instruction": task_spec(task).instruction, **presentation(qid, row[1]),
                "lease_expires": row[2], "lease_s": hc.lease_s,
                "progress": {"labelled_by_you": mine, "pending": pending}}

    def own_lease(db, qid: int | None, lease_id: str, who: str) -> tuple[int, int, float] | None:
        """(query_id, swapped, expires) of this annotator's lease with this id, if it still exists. A
        lease is replaced (new id) when someone leases the query again, and deleted when answered."""
        sql = "SELECT query_id, swapped, expires FROM leases WHERE lease_id=? AND annotator=?"
        row = db.execute(sql + ("" if qid is None else " AND query_id=?"),
                         (lease_id, who) if qid is None else (lease_id, who, qid)).fetchone()
        return tuple(row) if row else None

    @app.post("/api/leases/{lease_id}/renew", summary="Keep holding a leased query while its clips are open",
              responses={409: {"description": "the lease is gone: expired and leased again, or answered"}})
    def renew(lease_id: str = PathParam(pattern=LEASE_ID), who: str = Depends(annotator)) -> dict:
        with lock, store.transaction() as db:
            lease = own_lease(db, None, lease_id, who)
            if lease is None:
                raise HTTPException(409, "this lease is no longer yours (it expired and the query was leased "
                                         "again, or it was answered); load the next query")
            expires = time.time() + hc.lease_s
            db.execute("UPDATE leases SET expires=? WHERE lease_id=?", (expires, lease_id))
        return {"query_id": lease[0], "lease_id": lease_id, "lease_expires": expires, "lease_s": hc.lease_s}

    @app.get("/api/queries/{qid}/clip/{side}", summary="One clip of a query as H.264 MP4",
             response_class=FileResponse, responses={200: {"content": {"video/mp4": {}}},
                                                     409: {"description": "the lease is not this annotator's"}})
    def clip(qid: int, side: Literal["left", "right"], who: str = Depends(annotator),
             lease: str | None = Query(None, pattern=LEASE_ID, description="the lease id from /api/next")):
        payload = store.query_payload(qid) if 0 <= qid < 2**63 else None
        if payload is None:
            raise HTTPException(404, "no such query")
        if lease is not None:
            with lock, store.transaction() as db:
                held = own_lease(db, qid, lease, who)
            if held is None:
                raise HTTPException(409, "this lease is no longer yours; load the next query")
            swapped = bool(held[1])
        else:  # no lease named: the annotator's current lease, else the natural order
            r = store.execute("SELECT swapped FROM leases WHERE query_id=? AND annotator=?", (qid, who))
            swapped = bool(r and r[0][0])
        which = (1 if side == "left" else 0) if swapped else (0 if side == "left" else 1)
        try:
            path = clips.clip(qid, which, payload)
        except ValueError as e:
            raise HTTPException(422, f"query cannot be rendered: {e}") from None
        return FileResponse(path, media_type="video/mp4")

    @app.post("/api/queries/{qid}/label", summary="Submit a label for the presentation you were shown (idempotent)",
              responses={404: {"description": "no such query"},
                         409: {"description": "the lease is not (or no longer) yours, or the query is labelled"}})
    def submit(qid: int, body: LabelIn, who: str = Depends(annotator)) -> dict:
        if not 0 <= qid < 2**63:
            raise HTTPException(404, "no such query")
        now = time.time()
        with lock, store.transaction() as db:
            if db.execute("SELECT 1 FROM queries WHERE id=?", (qid,)).fetchone() is None:
                raise HTTPException(404, "no such query")
            mine = db.execute("SELECT choice, raw, lease_id FROM annotations WHERE query_id=? AND annotator=?",
                              (qid, who)).fetchone()
            if mine is not None:
                # the same button for the same presentation again is a resend (its swap was undone then)
                if mine[2] != body.lease_id or mine[1] != body.choice:
                    raise HTTPException(409, "you already labelled this query differently")
                seq = db.execute("SELECT seq FROM labels WHERE query_id=?", (qid,)).fetchone()
                return {"query_id": qid, "choice": pb.PreferenceLabel.Choice.Name(mine[0]), "seq": seq[0] if seq
                        else None, "idempotent": True}
            lease = own_lease(db, qid, body.lease_id, who)
            if lease is None:
                # Never read with someone else's presentation: the lease named is gone or not this annotator's.
                other = db.execute("SELECT annotator, expires FROM leases WHERE query_id=?", (qid,)).fetchone()
                why = ("another annotator holds this query" if other and other[0] != who and other[1] > now
                       else "this lease is no longer yours (it expired and the query was leased again, or it was "
                            "answered)")
                raise HTTPException(409, why)
            swapped = bool(lease[1])
            choice = {"equal": EQUAL, "skip": NOPREF}.get(body.choice)
            if choice is None:  # undo the page's left/right swap
                choice = (FIRST if body.choice == "left" else SECOND) if not swapped else \
                    (SECOND if body.choice == "left" else FIRST)
            label = db.execute("SELECT seq FROM labels WHERE query_id=?", (qid,)).fetchone()
            if label is not None and not overlap_query(qid):
                raise HTTPException(409, "this query is already labelled")
            db.execute("INSERT INTO annotations(query_id, annotator, choice, raw, created, lease_id) "
                       "VALUES (?,?,?,?,?,?)", (qid, who, choice, body.choice, now, body.lease_id))
            if label is None:
                cur = db.execute("INSERT INTO labels(query_id, choice, source, annotator, raw, created) "
                                 "VALUES (?,?,?,?,?,?)", (qid, choice, "human", who, body.choice, now))
                db.execute("UPDATE queries SET status='labelled' WHERE id=?", (qid,))
                seq = cur.lastrowid
            else:
                seq = label[0]
            db.execute("DELETE FROM leases WHERE query_id=?", (qid,))
        return {"query_id": qid, "choice": pb.PreferenceLabel.Choice.Name(choice), "seq": seq, "idempotent": False}

    @app.get("/api/stats", summary="Progress, per-annotator counts, agreement and accuracy")
    def stats(who: str = Depends(annotator)) -> dict:
        counts = store.counts()
        per = {}
        for name, n, skipped in store.execute(
                "SELECT annotator, COUNT(*), SUM(choice=?) FROM annotations GROUP BY annotator", (NOPREF,)):
            per[name] = {"labels": n, "skipped": skipped}
        hour = store.execute("SELECT COUNT(*) FROM annotations WHERE created>?", (time.time() - 3600,))[0][0]
        pairs = store.execute(
            "SELECT a.choice, b.choice FROM annotations a JOIN annotations b ON a.query_id=b.query_id AND a.id<b.id "
            "WHERE a.choice!=? AND b.choice!=?", (NOPREF, NOPREF))
        agreement = sum(a == b for a, b in pairs) / len(pairs) if pairs else None
        skipped = store.execute("SELECT COUNT(*) FROM labels WHERE choice=?", (NOPREF,))[0][0]
        acc = store.accuracy()
        for name, choice, payload in store.execute(
                "SELECT a.annotator, a.choice, q.payload FROM annotations a JOIN queries q ON q.id=a.query_id "
                "WHERE a.choice IN (?, ?)", (FIRST, SECOND)):
            truth = true_preference(payload)
            if truth is not None:
                d = per[name]
                d["checked"] = d.get("checked", 0) + 1
                d["correct"] = d.get("correct", 0) + int((choice == SECOND) == (truth == 1.0))
        for d in per.values():
            d["accuracy"] = d.pop("correct", 0) / d["checked"] if d.get("checked") else None
        return {"pending": counts["queries_pending"], "labelled": counts["labels"] - skipped, "skipped": skipped,
                "per_annotator": per, "labels_last_hour": hour, "agreement": agreement,
                "agreement_pairs": len(pairs), "accuracy": acc["accuracy"], "you": who}

    return app


class HumanBackend:
    """Human mode: no automatic answers; the HTTP app writes labels, the loop publishes them."""

    name = "human"
    asynchronous = False
    external = True

    def __init__(self, cfg, db_dir: Path, offer: tuple[str, ...] = ("pending",)):
        self.cfg = cfg
        self.offer = offer
        self.server = None

    def start(self, store, drops) -> None:
        import uvicorn

        hc = self.cfg.labeller.human
        self.app = build_app(store, self.cfg, self.offer)
        config = uvicorn.Config(self.app, host=hc.host, port=hc.port, log_level="warning", access_log=False)
        self.server = uvicorn.Server(config)
        self.thread = threading.Thread(target=self.server.run, name="http", daemon=True)
        self.thread.start()
        deadline = time.time() + 15
        while not self.server.started and time.time() < deadline and self.thread.is_alive():
            time.sleep(0.05)
        if not self.server.started:
            raise RuntimeError(f"labelling page could not listen on {hc.host}:{hc.port}")
        print(f"labelling page on http://{hc.host}:{hc.port}/", flush=True)

    def close(self) -> None:
        if self.server is not None:
            self.server.should_exit = True
            self.thread.join(10)
            self.app.state.clips.close()
