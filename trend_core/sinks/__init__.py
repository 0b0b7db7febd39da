"""Metrics sinks: every metric a run records goes through :class:`Metrics` to each sink.

A sink is one module in this package (or any importable module, named by its dotted path) that
defines ``SINK``, a :class:`Sink` subclass; ``train.sinks`` names the ones a run uses beside the two
that are always written (``jsonl``: metrics.jsonl, which resume and `trend plot` read; ``csv``:
eval.csv). Adding a sink is adding one file.
"""

from __future__ import annotations

import importlib
import importlib.util
import math
import time
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

ALWAYS = ("jsonl", "csv")


class Sink:
    """One destination of metrics records. ``step`` is the record's env step (or, for a process
    that has none, the record's number within its kind)."""

    def __init__(self, folder: Path, cfg: Any | None = None):
        self.folder = folder
        self.cfg = cfg  # the run's TrendConfig, when the run folder knows it

    def log(self, kind: str, step: int, wall_time: float, fields: dict[str, Any]) -> None:
        raise NotImplementedError

    def video(self, tag: str, frames: np.ndarray, step: int, fps: int) -> None:
        """(T, H, W, 3) uint8 frames; sinks that cannot show video ignore it."""

    def truncate_after(self, step: int) -> None:
        """On resume: records after ``step`` were written by the run past its checkpoint."""

    @classmethod
    def clear(cls, folder: Path) -> None:
        """On a fresh start in an old folder: remove what an earlier run wrote (no sink is open)."""

    def flush(self) -> None:
        pass

    def close(self) -> None:
        pass


def sink_class(name: str) -> type[Sink]:
    module = importlib.import_module(name if "." in name else f"{__name__}.{name}")
    cls = getattr(module, "SINK", None)
    if not (isinstance(cls, type) and issubclass(cls, Sink)):
        raise ValueError(f"metrics sink {name!r}: module {module.__name__} defines no SINK (a Sink subclass)")
    return cls


def check_sink_name(name: str) -> str:
    """Config validation: the name imports as a sink (a missing optional package, e.g. wandb, is
    reported when the sink opens, so configs stay loadable where it is not installed)."""
    module = name if "." in name else f"{__name__}.{name}"
    try:
        spec = importlib.util.find_spec(module)
    except ModuleNotFoundError:  # a dotted name whose package is missing
        spec = None
    if spec is None:
        where = f"trend_core/sinks/{name}.py" if "." not in name else module
        raise ValueError(f"unknown metrics sink {name!r}: no module {where}")
    return name


def scalars(fields: dict[str, Any]) -> dict[str, float]:
    """The numeric, finite fields of a record (booleans as 0/1): what scalar sinks plot."""
    out = {}
    for k, v in fields.items():
        if isinstance(v, bool | int | float | np.integer | np.floating) and math.isfinite(float(v)):
            out[k] = float(v)
    return out


class Metrics:
    """Fans records out to the sinks. Sinks open on the first record, so building a run folder to
    read it (plots, `trend eval`) or to clear it never creates files."""

    def __init__(self, folder: str | Path, names: Sequence[str] = ("tensorboard",), cfg: Any | None = None):
        self.folder = Path(folder)
        self.names = list(dict.fromkeys([*ALWAYS, *names]))
        self.cfg = cfg
        self._sinks: list[Sink] | None = None
        self._counts: dict[str, int] = {}

    @property
    def sinks(self) -> list[Sink]:
        if self._sinks is None:
            self._sinks = [sink_class(n)(self.folder, self.cfg) for n in self.names]
        return self._sinks

    def log(self, kind: str, fields: dict[str, Any], step: int | None = None) -> None:
        """``step``: the x-axis; default the record's env_steps, else its number within its kind."""
        n = self._counts.get(kind, 0)
        self._counts[kind] = n + 1
        if step is None:
            step = int(fields["env_steps"]) if isinstance(fields.get("env_steps"), int | np.integer) else n
        wall = time.time()
        for s in self.sinks:
            s.log(kind, step, wall, fields)

    def video(self, tag: str, frames: np.ndarray, step: int, fps: int = 20) -> None:
        for s in self.sinks:
            s.video(tag, frames, step, fps)

    def truncate_after(self, step: int) -> None:
        for s in self.sinks:
            s.truncate_after(step)

    def clear(self) -> None:
        self.close()
        self._counts.clear()
        for n in self.names:
            sink_class(n).clear(self.folder)

    def flush(self) -> None:
        for s in self._sinks or []:
            s.flush()

    def close(self) -> None:
        for s in self._sinks or []:
            s.close()
        self._sinks = None
