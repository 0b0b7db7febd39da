"""A run's labels exported to Parquet, imported into a fresh run folder, served by that run's
labeller to a learner's label fetcher over Zenoh, and exported again: the same bytes. Real labeller
processes, real Zenoh sessions, real SQLite files; the file is read back with pyarrow and pandas."""

from __future__ import annotations

import json
import subprocess
import sys
import time

import numpy as np
import pandas as pd
import pyarrow.parquet as pq
import pytest

from services.bus import trend_pb2 as pb
from services.bus.codec import decode_segment, encode_segment
from services.bus.keys import Keys
from services.bus.session import open_session
from services.config import BusConfig
from services.labeller.dataset import SCHEMA
from services.labeller.store import LabelStore
from services.learner.recovery import LabelFetcher
from tests.human_helpers import ROOT, FakeLearner, LabellerProcess, segments
from tests.svc_helpers import wait_for
from trend_core.provenance import provenance

pytestmark = pytest.mark.slow


def _trend(*args: str) -> dict:
    r = subprocess.run([sys.executable, "-m", "services.cli", *args], capture_output=True, text=True, cwd=ROOT)
    assert r.returncode == 0, r.stderr
    return json.loads(r.stdout.strip().splitlines()[-1])


def _query(qid: int, seg0, seg1, run: str = "h") -> pb.PreferenceQuery:
    q = pb.PreferenceQuery(run=run, id=qid, task="button-press-v3", round=2, created=time.time())
    encode_segment(seg0, run, "button-press-v3", out=q.seg0)
    encode_segment(seg1, run, "button-press-v3", out=q.seg1)
    return q


def _original_run(run_a) -> tuple[dict[int, pb.PreferenceQuery], dict]:
    """Six scripted labels over Zenoh, then two human annotations of one query and a given-up query."""
    lab = LabellerProcess(run_a, {"TREND_TEACHER__EPS": "0.3"})
    lab.start()
    learner = FakeLearner(lab.endpoint)
    segs = segments(12, seed=4)
    try:
        learner.wait_connected()
        for i in range(6):
            learner.ask(100 + i, segs[2 * i], segs[2 * i + 1])
        wait_for(lambda: len(learner.labels) == 6, 60, "six scripted labels")
    finally:
        learner.close()
        lab.stop()
    asked = dict(learner.asked)
    store = LabelStore(run_a / "labeller" / "labels.sqlite3")
    for qid, (a, b) in ((200, (segs[1], segs[0])), (201, (segs[3], segs[2]))):
        asked[qid] = _query(qid, a, b)
        store.add_query(qid, "button-press-v3", 2, asked[qid].SerializeToString())
    lease, _ = store.lease_next("alice", "button-press-v3", ("pending",), 60, lambda: True)
    assert lease.query_id == 200
    store.submit_annotation(200, "alice", lease.lease_id, "left", False)  # shown swapped: sigma_1 preferred
    store.mark_failed(201, "scripted failure", max_attempts=1)  # given up: stored, never labelled
    lease, _ = store.lease_next("bob", "button-press-v3", ("pending",), 60, lambda: False, lambda q: True)
    assert lease.query_id == 200  # a second opinion
    store.submit_annotation(200, "bob", lease.lease_id, "left", True)  # not swapped: sigma_0
    store.close()
    prov = provenance("cpu")
    (run_a / "config.json").write_text(json.dumps({"run": "h", "provenance": prov}))
    return asked, prov


def _fetch_served(endpoint: str, run: str) -> list[pb.LabelRecord]:
    """What a learner's label fetcher gets from the labeller's labels queryable."""
    session = open_session(BusConfig(connect=[endpoint]))
    try:
        wait_for(lambda: list(session.liveliness().get(Keys(run).alive_all, timeout=1.0)), 30, "the labeller")
        fetcher = LabelFetcher(session, Keys(run).labels)
        fetcher.ask(0, "recover")
        pages: list = []
        wait_for(lambda: pages.extend(fetcher.done()) or pages, 30, "the labels page")
    finally:
        session.close()
    assert pages[0].answered
    return pages[0].records


def test_labels_export_import_serve_export_round_trip(tmp_path):
    run_a, run_b = tmp_path / "a", tmp_path / "b"
    run_a.mkdir()
    run_b.mkdir()
    asked, prov = _original_run(run_a)
    first = tmp_path / "a.parquet"
    out = _trend("labels", "export", str(run_a), "--out", str(first))
    assert out["rows"] == 8 and out["sources"] == ["human", "scripted"]

    # read back with pyarrow: the schema is the declared one, and the values are the queries' own
    table = pq.read_table(first)
    assert table.schema.equals(SCHEMA) and json.loads(table.schema.metadata[b"trend"])["version"] == 1
    rows = {r["query_id"]: r for r in table.to_pylist()}
    assert sorted(rows) == sorted(asked)
    for qid, q in asked.items():
        r = rows[qid]
        for name, seg in (("seg0", q.seg0), ("seg1", q.seg1)):
            want = decode_segment(seg, "h")
            got = r[name]
            assert np.array_equal(np.asarray(got["obs"]["values"], np.float32).reshape(got["obs"]["shape"]), want.obs)
            assert np.array_equal(np.asarray(got["rewards"]["values"], np.float32), want.rewards)
            assert np.array_equal(np.asarray(got["successes"]["values"]), want.successes)
            qpos = np.asarray(got["physics"]["qpos"]["values"]).reshape(got["physics"]["qpos"]["shape"])
            assert np.array_equal(qpos, want.physics.qpos)
        assert r["run"] == "h" and r["round"] == q.round and json.loads(r["provenance"]) == prov
    store = LabelStore(run_a / "labeller" / "labels.sqlite3")
    stored = {s.query_id: s for s in store.labels_since(0)}
    store.close()
    for qid in range(100, 106):
        lab = rows[qid]["label"]
        assert lab["choice"] == pb.PreferenceLabel.Choice.Name(stored[qid].choice) and lab["source"] == "scripted"
        assert lab["seq"] == stored[qid].seq and rows[qid]["annotations"][0]["source"] == "scripted"
    assert rows[200]["label"]["choice"] == "SECOND" and rows[200]["label"]["y"] == 1.0
    assert [(a["annotator"], a["choice"], a["raw"]) for a in rows[200]["annotations"]] == [
        ("alice", "SECOND", "left"), ("bob", "FIRST", "left")]
    assert rows[201]["status"] == "exhausted" and rows[201]["label"] is None and rows[201]["attempts"] == 1
    sidecar = json.loads((tmp_path / "a.parquet.json").read_text())
    assert sidecar["format"] == "trend-labels" and sidecar["rows"] == 8 and set(sidecar["columns"]) == set(
        SCHEMA.names)
    df = pd.read_parquet(first)
    assert len(df) == 8 and list(df.columns) == SCHEMA.names

    # imported into a fresh run "h2": its labeller serves them to a learner like its own
    assert _trend("labels", "import", str(first), "--run-dir", str(run_b))["labels"] == 7
    lab = LabellerProcess(run_b, {}, run="h2")
    lab.start()
    try:
        served = _fetch_served(lab.endpoint, "h2")
    finally:
        lab.stop()
    labelled = sorted((r["label"]["seq"], qid) for qid, r in rows.items() if r["label"])
    assert [r.label.query_id for r in served] == [qid for _, qid in labelled] and len(served) == 7
    for rec in served:
        r = rows[rec.label.query_id]
        assert rec.label.run == "h2" and rec.query.run == "h2"  # a learner of run h2 accepts them
        assert pb.PreferenceLabel.Choice.Name(rec.label.choice) == r["label"]["choice"]
        assert rec.label.seq == r["label"]["seq"] and rec.label.created == r["label"]["created"]
        seg1 = decode_segment(rec.query.seg1, "h2", 39, 4)
        assert np.array_equal(seg1.rewards, decode_segment(asked[rec.label.query_id].seg1, "h").rewards)

    # and exported again from the new run: the same bytes, file and sidecar
    second = tmp_path / "b.parquet"
    _trend("labels", "export", str(run_b), "--out", str(second))
    assert second.read_bytes() == first.read_bytes()
    assert (tmp_path / "b.parquet.json").read_bytes() == (tmp_path / "a.parquet.json").read_bytes()
    with pytest.raises(subprocess.CalledProcessError):  # import seeds a new store only
        subprocess.run([sys.executable, "-m", "services.cli", "labels", "import", str(first), "--run-dir", str(run_b)],
                       check=True, capture_output=True, cwd=ROOT)

    # the selector comparison runs on the exported set: every labelled pair, its noise from the file
    r = subprocess.run([sys.executable, "bench/denoise.py", "--labels", str(first), "--quick", "--variants", "none",
                        "tri", "--plot", ""], capture_output=True, text=True, cwd=ROOT)
    assert r.returncode == 0, r.stderr
    res = json.loads(r.stdout.strip().splitlines()[-1])
    labelled = [x for x in rows.values() if x["label"] and x["label"]["y"] is not None]
    truth = [float(sum(x["seg1"]["rewards"]["values"]) > sum(x["seg0"]["rewards"]["values"])) for x in labelled]
    wrong = sum(x["label"]["y"] != t for x, t in zip(labelled, truth, strict=True))
    assert res["pairs"] == 7 and res["label_noise"] == pytest.approx(wrong / 7)
    assert set(res["variants"]) == {"none", "tri"} and all(0 <= v["clean_ratio"] <= 1 for v in res["variants"].values())
