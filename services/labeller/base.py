"""The one interface every labelling backend implements, and its one error type.

A backend is built as ``Backend(cfg, db_dir, counters)`` and declares how the labeller's loop
drives it, instead of the loop probing it:

- ``asynchronous = False``: the loop calls ``label()`` and stores the answer at once (scripted).
- ``asynchronous = True``: the loop calls ``prepare()`` on its own thread (rendering needs its GL
  context), then ``run()`` in one of ``max_concurrency`` worker threads (vlm).
- ``external = True``: answers are written to the store by someone else (the labelling page); the
  loop never asks and only publishes what was committed (human).

A failed answer raises ``LabelError``: never a label; the query is marked failed, retried after
``retry_failed_after_s`` and given up after ``max_attempts`` attempts (None: never).
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Any

from trend_core.segments import Segment


@dataclass
class Answer:
    choice: int  # PreferenceLabel.Choice
    source: str
    annotator: str = ""
    raw: str = ""


class LabelError(Exception):
    """A query this backend could not answer this time. ``kind`` names why (counted as
    ``labeller:failed:<kind>``); ``detail`` says it in the cause's own words (for the audit log)."""

    NOT_TRIED = ("circuit_open",)  # refused before anything was asked: not an attempt

    def __init__(self, kind: str, detail: str = "", status: int | None = None, attempted: bool | None = None):
        super().__init__(f"{kind}: {detail}")
        self.kind, self.detail, self.status = kind, detail, status
        self._attempted = attempted  # None: judged by kind

    @property
    def attempted(self) -> bool:
        """Whether this failure counts against the query's attempt budget."""
        return self.kind not in self.NOT_TRIED if self._attempted is None else self._attempted


class LabelBackend:
    """Defaults for the declared attributes; a backend overrides what it does."""

    name = "base"
    asynchronous = False
    external = False
    max_concurrency = 1
    max_attempts: int | None = None
    retry_failed_after_s: float | None = None

    def __init__(self, cfg: Any, db_dir: Path, counters: Any):  # ServiceConfig, labeller folder, DropCounter
        self.cfg, self.db_dir, self.counters = cfg, Path(db_dir), counters

    def start(self, store: Any) -> None:
        """Called once the store is open and before the loop runs (the human page starts here)."""

    def label(self, query_id: int, seg0: Segment, seg1: Segment) -> Answer:
        raise LabelError("unsupported", f"{self.name} does not answer queries itself")

    def prepare(self, query_id: int, seg0: Segment, seg1: Segment) -> Any:
        """On the loop's thread; raise ValueError for a query that can never be answered."""
        return query_id, seg0, seg1

    def run(self, job: Any) -> Answer:
        """In a worker thread (asynchronous backends)."""
        return self.label(*job)

    def close(self) -> None:
        """Release what ``__init__`` / ``start`` opened."""


# mode -> "module:Class": imported only when chosen (the human page pulls in FastAPI, vlm the SDKs).
# A new mode is one module and one line here, plus its config section in services/config.py.
MODES = {
    "scripted": "services.labeller.backends:ScriptedBackend",
    "vlm": "services.labeller.backends:VlmBackend",
    "human": "services.labeller.human:HumanBackend",
}


def backend_class(mode: str) -> type[LabelBackend]:
    import importlib

    if mode not in MODES:
        raise ValueError(f"unknown labeller mode {mode!r}; known: {', '.join(MODES)}")
    module, _, cls = MODES[mode].partition(":")
    return getattr(importlib.import_module(module), cls)


def make_backend(mode: str, cfg: Any, db_dir: Path, counters: Any) -> LabelBackend:
    return backend_class(mode)(cfg, db_dir, counters)
