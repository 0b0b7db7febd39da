"""Label accuracy of a labeller's stored answers against the true preference.

Reads the labeller's SQLite file (queries carry both segments' ground-truth rewards in
simulation), takes the N most recent labels, and reports the share that agree with the segment
with the larger true return — the VLM's (or annotators') label accuracy; 1 - accuracy is the
noise rate the paper measured (36.4% for Gemini-1.5-Flash on Drawer-Open). The same figure per
backend (scripted, human, vlm:<model>@<sdk> for google-genai, google-generativeai or openai), as the
labeller's status reports it, and the queries that failed (to be retried) or were given up on.

    python bench/vlm_accuracy.py runs/drawer-vlm/labeller/labels.sqlite3 --n 500
"""

from __future__ import annotations

import argparse
import sqlite3

from _common import emit

from services.labeller.store import LabelStore


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("db", help="labeller SQLite file (<run>/labeller/labels.sqlite3)")
    p.add_argument("--n", type=int, default=None, help="most recent N labels (default: all)")
    p.add_argument("--quick", action="store_true", help="accepted for uniformity; the script is already quick")
    args = p.parse_args()
    store = LabelStore(args.db)
    acc = store.accuracy(args.n)
    counts = store.counts()
    with sqlite3.connect(args.db) as c:
        sources = dict(c.execute("SELECT source, COUNT(*) FROM labels GROUP BY source").fetchall())
    store.close()

    def pct(a: float | None) -> str:
        return "n/a" if a is None else f"{100 * a:.1f}%"

    a = acc["accuracy"]
    print(f"{acc['labels_checked']} labels checked ({sources}); accuracy {pct(a)}, no-preference "
          f"{acc['no_preference']}, failed queries {counts['queries_failed']}, given up {counts['queries_exhausted']}")
    for name, b in acc["accuracy_by_backend"].items():
        print(f"  {name}: {b['labels_checked']} labels, accuracy {pct(b['accuracy'])}, "
              f"no-preference {b['no_preference']}")
    emit({"bench": "vlm_accuracy", **acc, "noise_rate": None if a is None else 1 - a, "sources": sources,
          "failed_queries": counts["queries_failed"], "exhausted_queries": counts["queries_exhausted"]})


if __name__ == "__main__":
    main()
