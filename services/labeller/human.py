"""Human labelling: a FastAPI app inside the labeller, served by uvicorn.

Annotators pull a query (a lease, so two people never hold the same one), watch both clips,
and submit left / right / equal / skip. Every label is committed to SQLite before the 2xx; the
labeller's loop then publishes it over Zenoh like any other label.
"""

from __future__ import annotations

import hmac
import random
import threading
import time
import zlib
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path
from typing import Any, Literal

from fastapi import Depends, FastAPI, HTTPException, Query, Request
from fastapi import Path as PathParam
from fastapi.responses import FileResponse, HTMLResponse, JSONResponse, Response
from fastapi.routing import APIRoute
from pydantic import BaseModel, ConfigDict, Field

from services.bus import trend_pb2 as pb
from services.bus.codec import decode_segment
from services.labeller.base import LabelBackend
from services.labeller.store import Rejected
from services.labeller.throttle import FailureThrottle
from services.labeller.web_headers import headers_for, page_csp
from trend_core.envs import task_spec

STATIC = Path(__file__).parent / "static"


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
AUTH_RESPONSES: dict[int | str, dict[str, Any]] = {
    401: {"description": "no bearer token"},
    403: {"description": "unknown token"},
    429: {"description": "too many wrong tokens from this address: wait the Retry-After seconds"},
}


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
    tokens = load_tokens(hc.tokens, hc.tokens_file)
    task = cfg.env.task
    clips = ClipRenderer(task, store.path.parent / "clips", hc.clip_size, hc.clip_fps)
    rng = random.Random(hc.shuffle_seed)  # None: OS entropy; a seed makes tests' presentations repeatable
    docs = {"docs_url": "/docs", "redoc_url": "/redoc", "openapi_url": "/openapi.json"} if hc.docs else \
        {"docs_url": None, "redoc_url": None, "openapi_url": None}
    app = FastAPI(title="TREND labelling", version="1",
                  description="Preference labelling for TREND: lease a query, watch both clips, answer.", **docs)
    app.state.clips = clips
    page_html = (STATIC / "index.html").read_text()
    page_policy = page_csp(page_html)
    docs_paths = ("/docs", "/docs/oauth2-redirect", "/redoc") if hc.docs else ()
    throttle = FailureThrottle(hc.auth_max_failures, hc.auth_window_s)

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

    # Added after limit_body, so it wraps it: its 413s carry the headers too.
    @app.middleware("http")
    async def security_headers(request: Request, call_next):
        response = await call_next(request)
        response.headers.update(headers_for(request.url.path, page_policy, docs_paths))
        return response

    def annotator(request: Request) -> str:
        auth = request.headers.get("authorization", "")
        scheme, _, token = auth.partition(" ")
        if not auth or scheme.lower() != "bearer" or not token:
            raise HTTPException(401, "missing bearer token", headers={"WWW-Authenticate": "Bearer"})
        client = request.client.host if request.client else "unknown"
        wait = throttle.retry_after(client)
        if wait is not None:  # checked before the token: a throttled client learns nothing about its guesses
            raise HTTPException(429, f"too many wrong tokens from this address; retry in {wait} s",
                                headers={"Retry-After": str(wait)})
        presented = token.strip().encode()
        # Every known token is compared, in constant time each, so the time taken says nothing either.
        matches = [name for known, name in tokens.items() if hmac.compare_digest(known.encode(), presented)]
        if matches:
            return matches[0]
        throttle.failed(client)
        raise HTTPException(403, "unknown token")

    def overlap_query(qid: int) -> bool:
        return (zlib.crc32(str(qid).encode()) % 1000) < hc.overlap * 1000

    @app.get("/", response_class=HTMLResponse, include_in_schema=False)
    def page() -> HTMLResponse:
        return HTMLResponse(page_html)  # the text the policy's hashes were taken from

    @app.get("/api/health", summary="Liveness and queue size (no token needed)")
    def health() -> dict:
        return {"status": "ok", "task": task, **store.counts()}

    def presentation(qid: int, lease_id: str) -> dict:
        return {"lease_id": lease_id, "left_clip": f"/api/queries/{qid}/clip/left?lease={lease_id}",
                "right_clip": f"/api/queries/{qid}/clip/right?lease={lease_id}"}

    @app.get("/api/next", summary="Lease the next query for this annotator",
             responses={204: {"description": "nothing to label right now"}})
    def next_query(who: str = Depends(annotator)):
        got = store.lease_next(who, task, offer, hc.lease_s, lambda: rng.random() < 0.5,
                               overlap_query if hc.overlap > 0 else None)
        if got is None:
            return Response(status_code=204)
        lease, progress = got
        qid = lease.query_id
        return {"query_id": qid, "task": task, "instruction": task_spec(task).instruction,
                **presentation(qid, lease.lease_id), "lease_expires": lease.expires, "lease_s": hc.lease_s,
                "progress": progress}

    @app.post("/api/leases/{lease_id}/renew", summary="Keep holding a leased query while its clips are open",
              responses={409: {"description": "the lease is gone: expired and leased again, or answered"}})
    def renew(lease_id: str = PathParam(pattern=LEASE_ID), who: str = Depends(annotator)) -> dict:
        lease = store.renew_lease(lease_id, who, hc.lease_s)
        if lease is None:
            raise HTTPException(409, "this lease is no longer yours (it expired and the query was leased "
                                     "again, or it was answered); load the next query")
        return {"query_id": lease.query_id, "lease_id": lease_id, "lease_expires": lease.expires,
                "lease_s": hc.lease_s}

    @app.get("/api/queries/{qid}/clip/{side}", summary="One clip of a query as H.264 MP4",
             response_class=FileResponse, responses={200: {"content": {"video/mp4": {}}},
                                                     409: {"description": "the lease is not this annotator's"}})
    def clip(qid: int, side: Literal["left", "right"], who: str = Depends(annotator),
             lease: str | None = Query(None, pattern=LEASE_ID, description="the lease id from /api/next")):
        payload = store.query_payload(qid) if 0 <= qid < 2**63 else None
        if payload is None:
            raise HTTPException(404, "no such query")
        if lease is not None:
            held = store.own_lease(qid, lease, who)
            if held is None:
                raise HTTPException(409, "this lease is no longer yours; load the next query")
            swapped = held.swapped
        else:  # no lease named: the annotator's current lease, else the natural order
            swapped = store.shown_swapped(qid, who)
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
        try:
            done = store.submit_annotation(qid, who, body.lease_id, body.choice, overlap_query(qid))
        except Rejected as e:
            raise HTTPException(404 if e.reason == "not_found" else 409, e.message) from None
        return {"query_id": qid, "choice": pb.PreferenceLabel.Choice.Name(done.choice), "seq": done.seq,
                "idempotent": done.idempotent}

    @app.get("/api/stats", summary="Progress, per-annotator counts, agreement and accuracy")
    def stats(who: str = Depends(annotator)) -> dict:
        counts, st = store.counts(), store.annotator_stats()
        return {"pending": counts["queries_pending"], "labelled": counts["labels"] - st["skipped"],
                "skipped": st["skipped"], "per_annotator": st["per_annotator"],
                "labels_last_hour": st["labels_last_hour"], "agreement": st["agreement"],
                "agreement_pairs": st["agreement_pairs"], "accuracy": store.accuracy()["accuracy"], "you": who}

    # Every token-guarded operation documents its auth answers (the schema is built on first request).
    for route in app.routes:
        if isinstance(route, APIRoute) and any(d.call is annotator for d in route.dependant.dependencies):
            route.responses = {**AUTH_RESPONSES, **route.responses}
    return app


class HumanBackend(LabelBackend):
    """Human mode: no automatic answers; the HTTP app writes labels, the loop publishes them."""

    name = "human"
    external = True
    offer: tuple[str, ...] = ("pending",)  # the query statuses annotators are offered

    def __init__(self, cfg: Any, db_dir: Path, counters: Any):
        super().__init__(cfg, db_dir, counters)
        self.server = None

    def start(self, store) -> None:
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


class HumanFallback(HumanBackend):
    """The labelling page beside a VLM (labeller.vlm.human_fallback): only the queries it gave up on."""

    offer = ("exhausted",)
