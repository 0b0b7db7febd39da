"""The services' sections of the one config file, on top of trend_core's algorithm sections."""

from __future__ import annotations

from pathlib import Path
from typing import Any, Literal

from pydantic import Field, field_validator, model_validator

from trend_core.config import TrendConfig, _Section, load_config


class BusConfig(_Section):
    mode: Literal["peer", "client", "router"] = "peer"
    listen: list[str] = Field(default_factory=list)  # e.g. ["tcp/0.0.0.0:7447"]
    connect: list[str] = Field(default_factory=list)  # e.g. ["tcp/router:7447"]
    multicast_scouting: bool = False  # off: explicit endpoints, works across Docker networks too
    zenoh_config: str | None = None  # a full Zenoh JSON5 file (TLS, access control), applied first

    @field_validator("listen", "connect")
    @classmethod
    def _endpoints(cls, v: list[str]) -> list[str]:
        for e in v:
            if "/" not in e:
                raise ValueError(f"endpoint {e!r} must look like tcp/HOST:PORT")
        return v


def resolve_actor_id(ident: str) -> str:
    """``auto``: the host name (unique per container replica), made safe for a key expression."""
    if ident != "auto":
        return ident
    import re
    import socket

    return re.sub(r"[^A-Za-z0-9_.-]", "-", socket.gethostname())[:64] or "actor"


def actor_seed_offset(ident: str, offset: int) -> int:
    """Distinct seeds per actor: the configured offset, or one derived from an ``auto`` id."""
    if offset or ident == "actor-0":
        return offset
    import zlib

    return zlib.crc32(ident.encode()) % 100_000 + 1


class ActorConfig(_Section):
    role: Literal["explore", "eval"] = "explore"
    id: str = Field("actor-0", pattern=r"^[A-Za-z0-9_.-]{1,64}$")  # "auto": the host name
    seed_offset: int = 0  # actor seed = train.seed * 1000 + seed_offset (distinct per actor)
    record_physics: bool = True  # needed by the vlm/human labellers to re-render clips
    num_envs: int = Field(1, ge=1, le=64)  # explore: envs stepped together, one batched policy call
    policy_wait_s: float = Field(30.0, gt=0)  # wait this long for a first policy, then act randomly
    eval_pause_s: float = Field(0.0, ge=0)  # eval actor: pause between episodes
    # The policy's forward pass: "native" compiles trend_core/native/policy.c with the machine's C
    # compiler on first use (reads the weights once per 4 rows; BLAS reads them once per row),
    # "numpy" through numpy/BLAS, "auto" native where it builds, else numpy with a warning.
    policy_kernel: Literal["auto", "native", "numpy"] = "auto"
    # Segments to wire bytes: "native" writes them from the recorder's buffers with
    # services/bus/native/segment_write.c (compiled on first use; the same bytes as protobuf's, in a
    # fraction of the time), "python" through protobuf, "auto" native where it builds, else protobuf.
    segment_write: Literal["auto", "native", "python"] = "auto"


class LearnerServiceConfig(_Section):
    publish_every: int = Field(100, ge=1)  # publish weights every K updates
    # Reward rounds: "sync" pauses SAC updates (and so the actors) until a round's labels are in or
    # label_timeout_s passed, lockstep with `trend train`; "async" never waits: labels are trained on
    # as they come (retrain_labels new ones, or the oldest untrained one retrain_after_s old). auto:
    # sync for the scripted labeller, async for vlm and human.
    rounds: Literal["auto", "sync", "async"] = "auto"
    # Where a reward round trains. "background": on a thread of its own while SAC keeps updating (and
    # the actors keep stepping) on the reward it has; the new reward lands, and relabels replay, when
    # the round is done. "inline": the loop waits for the round; with rounds = "sync" that is lockstep
    # with `trend train` (what bench/parity.py compares). "auto": background with async rounds (people,
    # a VLM: the labels trickle in anyway), inline with sync ones (the scripted labeller, as the CPU
    # protocol measured it). A run's first round is always inline: nothing can update before it.
    reward_training: Literal["auto", "background", "inline"] = "auto"
    label_timeout_s: float = Field(120.0, gt=0)  # a sync round gives up on missing labels after this
    retrain_labels: int = Field(50, ge=1)  # async: retrain the reward once this many new labels are in
    retrain_after_s: float = Field(300.0, gt=0)  # async: or once the oldest untrained label is this old
    checkpoint_every_s: float = Field(120.0, gt=0)
    credit_slack: int = Field(500, ge=0)  # env steps actors may run ahead of the update ratio
    status_every_s: float = Field(1.0, gt=0)
    # How arriving segments are checked: "native" through services/bus/native/segment_scan.c (built
    # with the machine's C compiler on first use; the same results as Python, in about half the time),
    # "python" through the Python decoder only, "auto" native where it builds, else Python with a warning.
    segment_check: Literal["auto", "native", "python"] = "auto"


class VlmConfig(_Section):
    # Gemini through either Google SDK, or "openai": any OpenAI-compatible server (vLLM, Ollama, OpenAI).
    backend: Literal["google-genai", "google-generativeai", "openai"] = "google-genai"
    # Required in vlm mode: a current model (the paper's gemini-1.5-flash is shut down).
    model: str | None = None
    # None: the SDK's own endpoint (Google's, OpenAI's); e.g. http://localhost:8000/v1 for vLLM
    base_url: str | None = None
    # The key's variable; None: GEMINI_API_KEY, or OPENAI_API_KEY for "openai". Or a file named by $<it>_FILE.
    api_key_env: str | None = None
    temperature: float = Field(0.0, ge=0, le=2)
    timeout_s: float = Field(60.0, gt=0)
    max_concurrency: int = Field(4, ge=1, le=64)
    requests_per_minute: float = Field(60.0, gt=0)
    max_retries: int = Field(4, ge=0, le=20)
    backoff_base_s: float = Field(1.0, ge=0)
    backoff_max_s: float = Field(30.0, ge=0)
    breaker_failures: int = Field(5, ge=1)
    breaker_cooldown_s: float = Field(60.0, gt=0)
    retry_failed_after_s: float = Field(120.0, gt=0)
    # Answers paid for per query (each a full describe + answer when two-stage): then it is given up for
    # good ("exhausted", counted), never turned into a label. A circuit-open refusal is not an attempt.
    max_attempts_per_query: int = Field(3, ge=1, le=100)
    human_fallback: bool = False  # also serve the labelling page (labeller.human.*) with the exhausted queries
    prompt: Literal["two_stage", "single_stage"] = "two_stage"
    prompt_version: str = Field("v1", pattern=r"^[A-Za-z0-9_.-]+$")  # services/labeller/prompts/<version>/
    frames: list[int] = Field(default_factory=lambda: [-1])  # step indices shown; -1 = last (RL-VLM-F)
    render_size: int = Field(224, ge=32, le=1024)
    image_size: int = Field(224, ge=32, le=1024)
    cameras: dict[str, str] = Field(default_factory=dict)  # per task; default trend_core.envs.TASKS
    crops: dict[str, tuple[float, float, float, float]] = Field(default_factory=dict)  # (l, t, r, b) fractions
    goals: dict[str, str] = Field(default_factory=dict)  # per task; default TASKS[task].instruction


class HumanConfig(_Section):
    host: str = "127.0.0.1"  # bind address: loopback unless you mean to expose it (compose sets 0.0.0.0)
    port: int = Field(8080, ge=0, le=65535)
    tokens: dict[str, str] = Field(default_factory=dict)  # annotator name -> bearer token
    tokens_file: str | None = None  # lines "name:token" (e.g. a Docker secret); merged with tokens
    lease_s: float = Field(300.0, gt=0)  # how long an annotator holds a query (the page renews it while open)
    shuffle_seed: int | None = None  # left/right shuffle; None: OS entropy (tests fix it to repeat presentations)
    overlap: float = Field(0.0, ge=0, le=1)  # share of queries offered to a second annotator (agreement)
    clip_fps: int = Field(20, ge=1, le=60)
    clip_size: int = Field(256, ge=64, le=1024)
    max_body_bytes: int = Field(4096, ge=256)
    # Token guessing: this many wrong tokens from one address within the window, and that address gets
    # 429 (Retry-After) on every token-bearing request until the window has passed. Others are untouched.
    auth_max_failures: int = Field(10, ge=1)
    auth_window_s: float = Field(60.0, gt=0)
    docs: bool = True  # false: no /docs, /redoc or /openapi.json (the API itself is unchanged)


class LabellerConfig(_Section):
    mode: Literal["scripted", "vlm", "human"] = "scripted"
    db: str | None = None  # SQLite file; default <run_dir>/labeller/labels.sqlite3
    reply_limit: int = Field(5000, ge=1, le=5000)  # labels per answer of the labels queryable (learners page)
    vlm: VlmConfig = VlmConfig()
    human: HumanConfig = HumanConfig()


class ServiceConfig(TrendConfig):
    bus: BusConfig = BusConfig()
    actor: ActorConfig = ActorConfig()
    learner: LearnerServiceConfig = LearnerServiceConfig()
    labeller: LabellerConfig = LabellerConfig()

    @model_validator(mode="after")
    def _vlm_needs_a_model(self) -> ServiceConfig:
        if self.labeller.mode == "vlm" and not self.labeller.vlm.model:
            raise ValueError("labeller.vlm.model must name a model in vlm mode (e.g. gemini-2.5-flash, or "
                             "the model an OpenAI-compatible server serves)")
        return self


def load_service_config(path: str | Path | None = None, environ: dict[str, str] | None = None,
                        overrides: dict[str, Any] | None = None) -> ServiceConfig:
    return load_config(path, environ, overrides, model=ServiceConfig)  # type: ignore[return-value]
