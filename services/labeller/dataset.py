"""A run's labels as a shareable dataset: Apache Parquet (one row per stored query) and a JSON sidecar.

``export_labels`` reads a run's labeller store; ``import_labels`` seeds a fresh run's store from a
file, after which the labeller serves those labels to a learner like any it stored itself (their
queries keep the id and run name they had; the labeller relabels the run name when serving them).
Export -> import -> export gives back the same bytes: rows in query-id order, no timestamps of the
export itself, each row's provenance kept in the store of the run that imported it.

Each segment is a struct of its protobuf fields; each array a struct {shape, values} with the values
flattened in C order (``np.asarray(values).reshape(shape)``).
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

from services.bus import trend_pb2 as pb
from services.bus.codec import PHYSICS_FIELDS, decode_segment, encode_segment
from services.labeller.store import LabelStore
from trend_core.segments import Segment, SegmentPhysics

FORMAT, VERSION = "trend-labels", 1
Choice = pb.PreferenceLabel.Choice
Y = {"FIRST": 0.0, "SECOND": 1.0, "EQUAL": 0.5}  # the learner's target: P(sigma_1 preferred); skips have none


def _array(value_type: pa.DataType) -> pa.DataType:
    return pa.struct([("shape", pa.list_(pa.int32())), ("values", pa.list_(value_type))])


# field -> (arrow value type, numpy dtype of the array)
SEGMENT_ARRAYS = {"obs": (pa.float32(), "<f4"), "actions": (pa.float32(), "<f4"), "rewards": (pa.float32(), "<f4"),
                  "successes": (pa.bool_(), "|b1"), "terminals": (pa.bool_(), "|b1")}
PHYSICS = PHYSICS_FIELDS  # float64 each, in the wire order
SEGMENT = pa.struct([("actor", pa.string()), ("episode", pa.uint64()), ("t0", pa.uint32()),
                     ("policy_version", pa.uint64()), ("task", pa.string()),
                     *[(f, _array(t)) for f, (t, _) in SEGMENT_ARRAYS.items()],
                     ("physics", pa.struct([(f, _array(pa.float64())) for f in PHYSICS])),
                     ("episode_end", pa.bool_()), ("seq", pa.uint64())])
LABEL = pa.struct([("seq", pa.int64()), ("choice", pa.string()), ("y", pa.float64()), ("source", pa.string()),
                   ("annotator", pa.string()), ("raw", pa.string()), ("created", pa.float64())])
ANNOTATION = pa.struct([("choice", pa.string()), ("source", pa.string()), ("annotator", pa.string()),
                        ("raw", pa.string()), ("created", pa.float64()), ("lease_id", pa.string())])
SCHEMA = pa.schema([
    ("query_id", pa.uint64()), ("run", pa.string()), ("round", pa.uint32()), ("task", pa.string()),
    ("query_created", pa.float64()), ("status", pa.string()), ("attempts", pa.int32()), ("error", pa.string()),
    ("seg0", SEGMENT), ("seg1", SEGMENT), ("label", LABEL), ("annotations", pa.list_(ANNOTATION)),
    ("provenance", pa.string())])
COLUMNS = {
    "query_id": "the learner's query id (unique within its run)",
    "run": "the run that asked the query", "round": "the reward round that asked it", "task": "Meta-World task",
    "query_created": "unix time the learner asked", "status": "pending | labelled | failed | exhausted",
    "attempts": "failed answer attempts (VLM)", "error": "why the last attempt failed",
    "seg0": "sigma_0 (picture 1, left unless swapped): obs (H+1, obs_dim), actions (H, act_dim), rewards (H,) "
            "ground truth, successes (H,), terminals (H,), physics (MuJoCo state to re-render each step)",
    "seg1": "sigma_1, as seg0",
    "label": "the label served to the learner: choice FIRST (sigma_0 preferred) | SECOND | EQUAL | NO_PREFERENCE, "
             "y = P(sigma_1 preferred) (null for NO_PREFERENCE), source scripted | vlm:<model> | human, raw answer",
    "annotations": "every answer given: each annotator's (source human, second opinions included), or the "
                   "scripted / VLM label itself",
    "provenance": "JSON: the asking run's commit, versions, host and device (its config.json)",
}


# ---- protobuf <-> arrow rows -------------------------------------------------------------------
# Rows hold one {shape, values} struct per array whatever layout the stored message has (packed, or
# an earlier sender's one Array per field); imports are written packed, as senders write today.
def _arr_out(a: np.ndarray) -> dict:
    return {"shape": list(a.shape), "values": a.reshape(-1).tolist()}


def _arr_in(d: dict, dtype: str) -> np.ndarray:
    return np.asarray(d["values"], dtype=dtype).reshape(d["shape"])


def segment_row(m: pb.Segment) -> dict:
    row: dict[str, Any] = {f: getattr(m, f) for f in ("actor", "episode", "t0", "policy_version", "task",
                                                       "episode_end", "seq")}
    seg = decode_segment(m, m.run)  # stored queries passed this check on arrival
    for f in SEGMENT_ARRAYS:
        row[f] = _arr_out(getattr(seg, f))
    row["physics"] = {f: _arr_out(getattr(seg.physics, f)) for f in PHYSICS} if seg.physics is not None else None
    return row


def segment_msg(row: dict, run: str, out: pb.Segment) -> None:
    phys = row["physics"]
    seg = Segment(**{f: _arr_in(row[f], dt) for f, (_, dt) in SEGMENT_ARRAYS.items()},
                  actor=row["actor"], episode=row["episode"], t0=row["t0"], policy_version=row["policy_version"],
                  physics=SegmentPhysics(**{f: _arr_in(phys[f], "<f8") for f in PHYSICS}) if phys else None)
    encode_segment(seg, run, row["task"], seq=row["seq"], episode_end=row["episode_end"], out=out)


# ---- export ------------------------------------------------------------------------------------
def run_provenance(run_dir: Path) -> dict | None:
    path = run_dir / "config.json"
    return json.loads(path.read_text()).get("provenance") if path.is_file() else None


def export_labels(run_dir: str | Path, out: str | Path, db: str | Path | None = None) -> dict:
    """Write ``out`` (Parquet) and ``out + '.json'`` (the sidecar); returns the sidecar."""
    run_dir, out = Path(run_dir), Path(out)
    db = Path(db) if db else run_dir / "labeller" / "labels.sqlite3"
    if not db.is_file():
        raise FileNotFoundError(f"no labeller store at {db}")
    own = run_provenance(run_dir)
    store = LabelStore(db)
    try:
        imported = store.imported_provenance()
        rows = [_row(store, r, imported, own) for r in store.export_rows()]
    finally:
        store.close()
    table = pa.Table.from_pylist(rows, schema=SCHEMA)
    meta = {"format": FORMAT, "version": VERSION, "rows": len(rows), "columns": COLUMNS,
            "runs": sorted({r["run"] for r in rows}), "sources": sorted({r["label"]["source"] for r in rows
                                                                         if r["label"]}),
            "arrow_schema": table.schema.to_string(show_schema_metadata=False).splitlines()}
    table = table.replace_schema_metadata({"trend": json.dumps({"format": FORMAT, "version": VERSION})})
    out.parent.mkdir(parents=True, exist_ok=True)
    pq.write_table(table, out, compression="zstd")
    Path(str(out) + ".json").write_text(json.dumps(meta, indent=2, sort_keys=True) + "\n")
    return meta


def _row(store: LabelStore, r: dict, imported: dict[str, str], own: dict | None) -> dict:
    q = pb.PreferenceQuery()
    q.ParseFromString(r.pop("payload"))
    label = r.pop("label")
    answers = r.pop("annotations")
    if label is not None:
        name = Choice.Name(label["choice"])
        label = {**label, "choice": name, "y": Y.get(name)}
        if label["source"] != "human":  # a human label is its first annotation, already in the list
            answers = [{"choice": name, "source": label["source"], "annotator": label["annotator"],
                        "raw": label["raw"], "created": label["created"], "lease_id": None}, *answers]
    answers = [{**a, "choice": Choice.Name(a["choice"]) if isinstance(a["choice"], int) else a["choice"]}
               for a in answers]
    prov = imported.get(q.run, json.dumps(own, sort_keys=True) if own is not None else None)
    return {**r, "query_id": q.id, "run": q.run, "round": q.round, "task": q.task, "query_created": q.created,
            "seg0": segment_row(q.seg0), "seg1": segment_row(q.seg1), "label": label, "annotations": answers,
            "provenance": prov}


# ---- import ------------------------------------------------------------------------------------
def read_labels(path: str | Path) -> pa.Table:
    table = pq.read_table(path)
    meta = json.loads((table.schema.metadata or {}).get(b"trend", b"{}"))
    if meta.get("format") != FORMAT:
        raise ValueError(f"{path}: not a TREND labels file (no 'trend' schema metadata)")
    if meta.get("version") != VERSION:
        raise ValueError(f"{path}: labels format version {meta.get('version')}, this build reads {VERSION}")
    return table.cast(SCHEMA)


def query_message(row: dict) -> pb.PreferenceQuery:
    q = pb.PreferenceQuery(run=row["run"], id=row["query_id"], task=row["task"], round=row["round"],
                           created=row["query_created"])
    segment_msg(row["seg0"], row["run"], q.seg0)
    segment_msg(row["seg1"], row["run"], q.seg1)
    return q


def import_labels(path: str | Path, run_dir: str | Path, db: str | Path | None = None) -> dict[str, int]:
    """Seed the (empty) labeller store of ``run_dir`` with a labels file."""
    rows = read_labels(path).to_pylist()
    db = Path(db) if db else Path(run_dir) / "labeller" / "labels.sqlite3"
    store = LabelStore(db)
    try:
        store.import_rows([{**r, "payload": query_message(r).SerializeToString(),
                            "label": r["label"] and {**r["label"], "choice": Choice.Value(r["label"]["choice"])},
                            "annotations": [{**a, "choice": Choice.Value(a["choice"])} for a in r["annotations"]
                                            if a["source"] == "human"]} for r in rows])
        counts = store.counts()
    finally:
        store.close()
    return {"queries": len(rows), **counts}
