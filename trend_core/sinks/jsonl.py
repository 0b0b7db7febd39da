"""metrics.jsonl: one JSON object per record (always written: resume and `trend plot` read it)."""

from __future__ import annotations

import json
import math
import os
from pathlib import Path
from typing import Any

from trend_core.sinks import Sink

FILE = "metrics.jsonl"


def _clean(v: Any) -> Any:
    if isinstance(v, float) and not math.isfinite(v):
        return None  # JSON has no NaN / inf
    return v


def _kept(line: str, step: int) -> bool:
    """A record at or before ``step``; a torn line (its writer killed mid-line) is not kept."""
    try:
        return json.loads(line).get("env_steps", 0) <= step
    except json.JSONDecodeError:
        return False


class JsonlSink(Sink):
    def log(self, kind: str, step: int, wall_time: float, fields: dict[str, Any]) -> None:
        rec = {"kind": kind, "time": wall_time, **{k: _clean(v) for k, v in fields.items()}}
        with open(self.folder / FILE, "a") as f:  # opened per record: a killed process loses nothing
            f.write(json.dumps(rec) + "\n")

    def truncate_after(self, step: int) -> None:
        path = self.folder / FILE
        if not path.exists():
            return
        keep = [line for line in path.read_text().splitlines() if _kept(line, step)]
        # Rewritten beside and renamed: a process killed while resuming never leaves a cut file.
        tmp = path.with_suffix(".jsonl.tmp")
        tmp.write_text("".join(line + "\n" for line in keep))
        os.replace(tmp, path)

    @classmethod
    def clear(cls, folder: Path) -> None:
        (folder / FILE).unlink(missing_ok=True)


SINK = JsonlSink
