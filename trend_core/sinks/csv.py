"""eval.csv: success rate and mean return against env steps, one row per evaluation."""

from __future__ import annotations

import csv
from pathlib import Path
from typing import Any

from trend_core.sinks import Sink

FILE = "eval.csv"
HEADER = ["env_steps", "success_rate", "mean_return"]


class CsvSink(Sink):
    def log(self, kind: str, step: int, wall_time: float, fields: dict[str, Any]) -> None:
        if kind != "eval":
            return
        path = self.folder / FILE
        new = not path.exists()
        with open(path, "a", newline="") as f:
            w = csv.writer(f)
            if new:
                w.writerow(HEADER)
            w.writerow([fields[k] for k in HEADER])

    def truncate_after(self, step: int) -> None:
        path = self.folder / FILE
        if not path.exists():
            return
        rows = list(csv.reader(path.open()))
        kept = [rows[0]] + [r for r in rows[1:] if int(r[0]) <= step]
        with open(path, "w", newline="") as f:
            csv.writer(f).writerows(kept)

    @classmethod
    def clear(cls, folder: Path) -> None:
        (folder / FILE).unlink(missing_ok=True)


SINK = CsvSink
