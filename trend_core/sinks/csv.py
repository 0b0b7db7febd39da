"""eval.csv: success rate and mean return against env steps, one row per evaluation."""

from __future__ import annotations

import csv
import os
from pathlib import Path
from typing import Any

from trend_core.sinks import Sink

FILE = "eval.csv"
HEADER = ["env_steps", "success_rate", "mean_return"]


def _whole(row: list[str]) -> bool:
    """A complete row; the last one may be torn (its writer killed mid-row) and is then not kept."""
    if len(row) != len(HEADER):
        return False
    try:
        int(row[0])
        float(row[1]), float(row[2])
    except ValueError:
        return False
    return True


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
        with path.open(newline="") as f:
            rows = list(csv.reader(f))
        kept = [HEADER] + [r for r in rows[1:] if _whole(r) and int(r[0]) <= step]
        # Rewritten beside and renamed: a process killed while resuming never leaves a cut file.
        tmp = path.with_suffix(".csv.tmp")
        with open(tmp, "w", newline="") as f:
            csv.writer(f).writerows(kept)
        os.replace(tmp, path)

    @classmethod
    def clear(cls, folder: Path) -> None:
        (folder / FILE).unlink(missing_ok=True)


SINK = CsvSink
