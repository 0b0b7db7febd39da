"""The VLM labeller: a VLM's preferences following RL-VLM-F's two-stage prompting (Gemini through
either Google SDK, or any OpenAI-compatible chat-completions server: vlm_openai.py).

Stage 1 shows both images (picture 1 = sigma_0, picture 2 = sigma_1) and asks for a description
of each and of their difference with respect to the task goal; stage 2 asks for one answer:
0, 1 or -1 ("cannot tell": stored as no preference, never trained on). Parsing is strict.

Every failure surfaces: 429, 5xx and timeouts are retried with exponential backoff and jitter,
then the query is marked failed (never turned into a label) and retried later; a circuit breaker
stops calling an endpoint that keeps failing. Requests and answers are recorded in SQLite without
the API key, and a cache keyed by (model, prompt, images) avoids paying twice.
"""

from __future__ import annotations

import hashlib
import json
import logging
import os
import random
import re
import sqlite3
import threading
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Literal

from services.labeller.base import LabelError
from services.labeller.render import SegmentRenderer, crop_resize, png_bytes
from services.labeller.vlm_openai import OpenAIBackend  # the SDK itself is imported when chosen
from trend_core.envs import task_spec

log = logging.getLogger("trend.vlm")
PROMPTS = Path(__file__).parent / "prompts"
_ANSWER = re.compile(r"^\s*(-1|0|1)\s*$")


class VlmError(LabelError):
    """A request that did not produce an answer. ``kind``: rate_limited | server | timeout | client |
    circuit_open | parse; ``detail``: what went wrong, in the exception's own words (for the audit log)."""


_KEY_IN_URL = re.compile(r"(key=)[^&\s'\"]+", re.IGNORECASE)


def describe(exc: Exception) -> str:
    """The exception's type and message, bounded, with any ``key=`` URL parameter blanked."""
    return _KEY_IN_URL.sub(r"\1***", f"{type(exc).__name__}: {exc}")[:500]


def parse_answer(text: str) -> int:
    """'0' -> sigma_0 preferred, '1' -> sigma_1, '-1' -> no preference. Anything else raises."""
    m = _ANSWER.match(text or "")
    if not m:
        raise VlmError("parse", f"not one of 0 / 1 / -1: {text[:80]!r}")
    return int(m.group(1))


def load_prompts(version: str) -> dict[str, str]:
    d = PROMPTS / version
    if not d.is_dir():
        raise ValueError(f"no prompt version {version!r} in {PROMPTS}")
    return {p.stem: p.read_text() for p in d.glob("*.txt")}


def key_sources(vc) -> tuple[str, str]:
    """The environment variable holding the key and the one naming a key file (a Docker secret):
    ``labeller.vlm.api_key_env`` and ``<it>_FILE``; by default GEMINI_API_KEY or OPENAI_API_KEY."""
    env_var = vc.api_key_env or ("OPENAI_API_KEY" if vc.backend == "openai" else "GEMINI_API_KEY")
    return env_var, f"{env_var}_FILE"


def read_api_key(env_var: str, file_var: str = "GEMINI_API_KEY_FILE") -> str | None:
    """From the environment, or from a file (a Docker secret). Never logged, never stored."""
    key = os.environ.get(env_var)
    if key:
        return key.strip()
    path = os.environ.get(file_var)
    if path and Path(path).is_file():
        text = Path(path).read_text().strip()
        return text or None
    return None


# ---- SDK backends -----------------------------------------------------------------------------
def classify(exc: Exception) -> VlmError:
    """Map either SDK's exceptions onto retryable / non-retryable kinds."""
    if isinstance(exc, VlmError):
        return exc
    status = getattr(exc, "code", None)
    if not isinstance(status, int):
        status = getattr(exc, "status_code", None)
    name = type(exc).__name__.lower()
    text = str(exc).lower()
    detail = describe(exc)
    if isinstance(status, int):
        if status == 429:
            return VlmError("rate_limited", detail, status)
        if status >= 500:
            return VlmError("server", detail, status)
        return VlmError("client", detail, status)
    if "timeout" in name or "timed out" in text or "deadline" in name or isinstance(exc, TimeoutError):
        return VlmError("timeout", detail)
    if "connect" in name or "connection" in text:
        return VlmError("server", detail)
    return VlmError("client", detail)


class GenaiBackend:
    """google-genai, the maintained SDK (default)."""

    name = "google-genai"

    def __init__(self, model: str, api_key: str, base_url: str | None, timeout_s: float, temperature: float):
        from google import genai
        from google.genai import types

        self.types = types
        opts = types.HttpOptions(timeout=int(timeout_s * 1000), base_url=base_url) if base_url else \
            types.HttpOptions(timeout=int(timeout_s * 1000))
        self.client = genai.Client(api_key=api_key, http_options=opts)
        self.model, self.temperature = model, temperature

    def generate(self, parts: list[str | bytes]) -> str:
        t = self.types
        contents = [t.Part.from_bytes(data=p, mime_type="image/png") if isinstance(p, bytes) else t.Part.from_text(
            text=p) for p in parts]
        resp = self.client.models.generate_content(
            model=self.model, contents=contents, config=t.GenerateContentConfig(temperature=self.temperature))
        return resp.text or ""


class GenerativeaiBackend:
    """google-generativeai, the legacy SDK named in the project brief (REST transport)."""

    name = "google-generativeai"

    def __init__(self, model: str, api_key: str, base_url: str | None, timeout_s: float, temperature: float):
        import warnings

        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            import google.generativeai as genai
        opts = {"api_endpoint": base_url} if base_url else None
        genai.configure(api_key=api_key, transport="rest", client_options=opts)
        self.model = genai.GenerativeModel(model)
        self.timeout_s, self.temperature = timeout_s, temperature

    def generate(self, parts: list[str | bytes]) -> str:
        # Blobs, not PIL images: the SDK would re-encode a PIL image (as WebP); we send our PNG as is.
        contents = [{"mime_type": "image/png", "data": p} if isinstance(p, bytes) else p for p in parts]
        resp = self.model.generate_content(contents, generation_config={"temperature": self.temperature},
                                           # retry=None: our client retries and counts every failure itself
                                           request_options={"timeout": self.timeout_s, "retry": None})
        return resp.text or ""


BACKENDS = {"google-genai": GenaiBackend, "google-generativeai": GenerativeaiBackend, "openai": OpenAIBackend}


# ---- reliability ------------------------------------------------------------------------------
class CircuitBreaker:
    """Open after ``threshold`` consecutive failures; half-open (one trial) after ``cooldown_s``."""

    def __init__(self, threshold: int, cooldown_s: float):
        self.threshold, self.cooldown_s = threshold, cooldown_s
        self.failures = 0
        self.opened_at: float | None = None
        self._lock = threading.Lock()

    def admit(self) -> Literal["closed", "trial"] | None:
        """``closed``: call; ``trial``: call, as the one probe of this cooldown; None: do not call."""
        with self._lock:
            if self.opened_at is None:
                return "closed"
            if time.time() - self.opened_at >= self.cooldown_s:
                self.opened_at = time.time()  # one trial per cooldown
                return "trial"
            return None

    def record(self, ok: bool) -> None:
        with self._lock:
            if ok:
                self.failures, self.opened_at = 0, None
            else:
                self.failures += 1
                if self.failures >= self.threshold:
                    self.opened_at = time.time()

    @property
    def open(self) -> bool:
        return self.opened_at is not None


class RateLimiter:
    """At most ``per_minute`` requests a minute, spaced evenly (thread-safe)."""

    def __init__(self, per_minute: float):
        self.interval = 60.0 / per_minute
        self.next_at = 0.0
        self._lock = threading.Lock()

    def wait(self) -> None:
        with self._lock:
            now = time.time()
            at = max(now, self.next_at)
            self.next_at = at + self.interval
        if at > now:
            time.sleep(at - now)


# ---- the audit log and cache --------------------------------------------------------------------
class VlmLog:
    SCHEMA = """
    CREATE TABLE IF NOT EXISTS vlm_requests (
        id INTEGER PRIMARY KEY AUTOINCREMENT, query_id INTEGER, stage TEXT, backend TEXT, model TEXT,
        prompt_version TEXT, prompt TEXT, image_sha256 TEXT, response TEXT, outcome TEXT, error TEXT,
        status INTEGER, latency_s REAL, attempt INTEGER, created REAL, message TEXT);
    CREATE TABLE IF NOT EXISTS vlm_cache (key TEXT PRIMARY KEY, raw TEXT, answer INTEGER, created REAL);
    """
    # outcome: ok | error (the request failed: error = kind, status = HTTP status, message = why) |
    # unparsable (answered, but not 0 / 1 / -1: message = the parser's reason)

    def __init__(self, path: Path):
        self._lock = threading.Lock()
        self._db = sqlite3.connect(path, check_same_thread=False, isolation_level=None)
        self._db.execute("PRAGMA journal_mode=WAL")
        self._db.executescript(self.SCHEMA)
        if "message" not in {r[1] for r in self._db.execute("PRAGMA table_info(vlm_requests)")}:
            self._db.execute("ALTER TABLE vlm_requests ADD COLUMN message TEXT")  # a log from an older version

    def record(self, **row) -> int:
        cols = ",".join(row)
        with self._lock:
            cur = self._db.execute(f"INSERT INTO vlm_requests({cols}) VALUES ({','.join('?' * len(row))})",
                                   tuple(row.values()))
            return cur.lastrowid

    def mark_unparsable(self, row_id: int, message: str) -> None:
        with self._lock:
            self._db.execute("UPDATE vlm_requests SET outcome='unparsable', error='parse', message=? WHERE id=?",
                             (message, row_id))

    def cached(self, key: str) -> tuple[str, int] | None:
        with self._lock:
            r = self._db.execute("SELECT raw, answer FROM vlm_cache WHERE key=?", (key,)).fetchone()
        return (r[0], r[1]) if r else None

    def store(self, key: str, raw: str, answer: int) -> None:
        with self._lock:
            self._db.execute("INSERT OR REPLACE INTO vlm_cache VALUES (?,?,?,?)", (key, raw, answer, time.time()))

    def close(self) -> None:
        with self._lock:
            self._db.close()


@dataclass
class VlmResult:
    answer: int  # 0, 1 or -1
    raw: str
    cached: bool


class VlmClient:
    """Two-stage (or single-stage) preference question with retries, breaker, rate limit, cache."""

    def __init__(self, cfg, backend, log_db: VlmLog, task: str, counters):
        self.cfg, self.backend, self.log_db, self.counters = cfg, backend, log_db, counters
        self.prompts = load_prompts(cfg.prompt_version)
        self.goal = cfg.goals.get(task) or task_spec(task).instruction
        self.breaker = CircuitBreaker(cfg.breaker_failures, cfg.breaker_cooldown_s)
        self.limiter = RateLimiter(cfg.requests_per_minute)
        self.rng = random.Random(0)

    def _call(self, qid: int, stage: str, parts: list[str | bytes], images_sha: str) -> tuple[str, int]:
        """The answer's text and its audit-log row."""
        cfg = self.cfg
        prompt_text = "\n".join(p for p in parts if isinstance(p, str))
        for attempt in range(cfg.max_retries + 1):
            admitted = self.breaker.admit()
            if admitted is None:
                self.counters.add("vlm:circuit_open")
                raise VlmError("circuit_open", "endpoint keeps failing; not calling it")
            self.limiter.wait()
            t0 = time.time()
            try:
                text = self.backend.generate(parts)
            except Exception as e:  # noqa: BLE001 (classified, counted, recorded, then re-raised)
                err = classify(e)
                self.breaker.record(False)
                self.counters.add(f"vlm:{err.kind}")
                self.log_db.record(query_id=qid, stage=stage, backend=self.backend.name, model=cfg.model,
                                   prompt_version=cfg.prompt_version, prompt=prompt_text, image_sha256=images_sha,
                                   response=None, outcome="error", error=err.kind, status=err.status,
                                   message=err.detail, latency_s=time.time() - t0, attempt=attempt,
                                   created=time.time())
                if admitted == "trial" and err.kind in ("rate_limited", "server", "timeout"):
                    # The probe of an endpoint that was already failing for every query: the outage's
                    # failure, not this query's, so it does not use up the query's attempts.
                    self.counters.add("vlm:trial_failed")
                    raise VlmError(err.kind, err.detail, err.status, attempted=False) from None
                if err.kind not in ("rate_limited", "server", "timeout") or attempt == cfg.max_retries:
                    raise err from None
                delay = min(cfg.backoff_max_s, cfg.backoff_base_s * 2**attempt) * (0.5 + self.rng.random())
                time.sleep(delay)
                continue
            self.breaker.record(True)
            self.counters.add("vlm:requests_ok")
            row = self.log_db.record(
                query_id=qid, stage=stage, backend=self.backend.name, model=cfg.model,
                prompt_version=cfg.prompt_version, prompt=prompt_text, image_sha256=images_sha, response=text,
                outcome="ok", error=None, status=200, latency_s=time.time() - t0, attempt=attempt, created=time.time())
            return text, row
        raise VlmError("server", "retries exhausted")

    def ask(self, qid: int, img0: bytes, img1: bytes) -> VlmResult:
        cfg = self.cfg
        images_sha = hashlib.sha256(img0).hexdigest() + "," + hashlib.sha256(img1).hexdigest()
        key = hashlib.sha256(json.dumps([cfg.model, cfg.prompt_version, cfg.prompt, self.goal, images_sha,
                                         cfg.temperature]).encode()).hexdigest()
        hit = self.log_db.cached(key)
        if hit is not None:
            self.counters.add("vlm:cache_hit")
            return VlmResult(hit[1], hit[0], True)
        p = self.prompts
        if cfg.prompt == "two_stage":
            describe = p["describe"].format(goal=self.goal)
            description, _ = self._call(qid, "describe", [describe, "Picture 1:", img0, "Picture 2:", img1], images_sha)
            raw, row = self._call(qid, "answer", [describe, "Picture 1:", img0, "Picture 2:", img1, description,
                                              p["answer"].format(goal=self.goal)], images_sha)
        else:
            raw, row = self._call(qid, "answer", [p["single"].format(goal=self.goal), "Picture 1:", img0, "Picture 2:",
                                              img1], images_sha)
        try:
            answer = parse_answer(raw)
        except VlmError as e:
            self.counters.add("vlm:parse")
            self.log_db.mark_unparsable(row, e.detail)
            raise
        self.log_db.store(key, raw, answer)
        return VlmResult(answer, raw, False)


class VlmImages:
    """Which frames of each segment the VLM sees, cropped and resized (rendered in the caller's thread)."""

    def __init__(self, cfg, task: str):
        self.cfg = cfg
        self.renderer = SegmentRenderer(task, cfg.render_size, cfg.render_size, cfg.cameras.get(task))
        self.crop = cfg.crops.get(task, task_spec(task).crop)  # per task in trend_core/tasks.py

    def image(self, seg) -> bytes:
        frames = self.renderer.frames(seg, list(self.cfg.frames))
        frames = [crop_resize(f, self.crop, self.cfg.image_size) for f in frames]
        import numpy as np

        return png_bytes(frames[0] if len(frames) == 1 else np.concatenate(frames, axis=1))
