"""A resumed learner gets every label stored since its checkpoint: however many (the labeller answers
a page at a time), and however late the labeller comes up (SAC goes on meanwhile). Real processes,
real Zenoh, the labeller's real SQLite file."""

from __future__ import annotations

import time
from pathlib import Path

import pytest

from services.bus import trend_pb2 as pb
from services.bus.codec import encode_segment
from services.labeller.store import LabelStore
from services.launcher import Launcher
from tests.human_helpers import segments
from tests.svc_helpers import metrics, since_resume, status, wait_for, write_config

pytestmark = pytest.mark.slow


def _checkpointed_run(tmp_path: Path, env: dict[str, str]) -> Launcher:
    """A learner and a labeller that met, then stopped in order: a checkpoint with label_seq 0."""
    # No actors: the learner only waits for data, so nothing but the stored labels reaches it.
    conf = write_config(tmp_path / "c.toml", steps=100_000, max_feedback=6000)
    la = Launcher(str(conf), tmp_path / "run", actors=0, steps=None, extra_env={"MUJOCO_GL": "egl", **env})
    la.start_learner()
    la.start_labeller()
    wait_for(lambda: any(r["role"] == "labeller" for r in metrics(la.run_dir, "joined")), 120, "the labeller")
    la.stop()
    assert la.child("learner").proc.returncode == 0 and metrics(la.run_dir, "checkpoint")
    la.children.clear()
    return la


def _store_published_labels(run_dir: Path, n: int) -> list[tuple[int, int]]:
    """n labels, each with its query (real segments), committed and marked published: the labeller
    answered and published them while no learner was there to hear it."""
    segs = segments(4)
    for s in segs:
        s.physics = None  # the learner does not render; smaller rows keep the 5,000-label case cheap
    store = LabelStore(run_dir / "labeller" / "labels.sqlite3")
    rows = []
    now = time.time()
    with store.transaction() as db:
        for i in range(n):
            qid = 1_000_000 + i
            q = pb.PreferenceQuery(run="t", id=qid, task="button-press-v3", round=0, created=now)
            encode_segment(segs[2 * (i % 2)], "t", "button-press-v3", out=q.seg0)
            encode_segment(segs[2 * (i % 2) + 1], "t", "button-press-v3", out=q.seg1)
            choice = pb.PreferenceLabel.FIRST if i % 3 else pb.PreferenceLabel.SECOND
            db.execute("INSERT INTO queries(id, task, round, payload, created, status) VALUES (?,?,?,?,?,'labelled')",
                       (qid, "button-press-v3", 0, q.SerializeToString(), now))
            db.execute("INSERT INTO labels(query_id, choice, source, annotator, raw, created, published) "
                       "VALUES (?,?,?,?,?,?,1)", (qid, choice, "scripted", "", "", now))
            rows.append((qid, choice))
    store.close()
    return rows


def _labels_held(run_dir: Path, n: int) -> bool:
    st = status(run_dir)
    return st.get("labels") == n and not st.get("final")


@pytest.mark.parametrize("reply_limit,n", [(50, 130), (None, 5050)], ids=["pages-of-50", "real-5000-cap"])
def test_a_resumed_learner_pages_through_every_label_since_its_checkpoint(tmp_path, reply_limit, n):
    env = {} if reply_limit is None else {"TREND_LABELLER__REPLY_LIMIT": str(reply_limit)}
    la = _checkpointed_run(tmp_path, env)
    _store_published_labels(la.run_dir, n)
    la.start_labeller()
    la.start_learner()
    try:
        try:
            wait_for(lambda: _labels_held(la.run_dir, n), 150, f"the learner to hold all {n} stored labels")
        except AssertionError:
            raise AssertionError(f"the learner holds {status(la.run_dir).get('labels')} of {n} labels") from None
        recs = wait_for(lambda: since_resume(la.run_dir, "recovered"), 30, "the recovery's record")
        # every stored label, the cursor at the last (a labeller joining later may start a second, empty recovery)
        assert sum(r["recovered_labels"] for r in recs) == n and recs[0]["label_seq"] == n
    finally:
        la.stop()
    # the cursor was checkpointed: the next resume asks only for what came after
    assert status(la.run_dir)["label_seq"] == n


def test_a_learner_resumed_while_the_labeller_is_down_goes_on_and_recovers_when_it_comes_back(tmp_path):
    la = _checkpointed_run(tmp_path, {})
    stored = _store_published_labels(la.run_dir, 40)
    t0 = time.time()
    la.start_learner()
    try:
        # SAC's loop runs (status.json is rewritten by the new process) while nobody answers for labels
        wait_for(lambda: status(la.run_dir).get("time", 0) > t0 and status(la.run_dir).get("recovering"), 60,
                 "the resumed learner's loop, still recovering")
        time.sleep(8)  # more than one 5 s query timeout: the learner has asked and got no answer
        assert status(la.run_dir)["labels"] == 0 and not since_resume(la.run_dir, "recovered")
        la.start_labeller()
        wait_for(lambda: _labels_held(la.run_dir, len(stored)), 90, "the stored labels once the labeller is up")
        # the labeller's arrival (its liveliness token) may start a second recovery: it finds nothing new
        wait_for(lambda: not status(la.run_dir)["recovering"], 30, "the recovery to end")
        recs = since_resume(la.run_dir, "recovered")
        assert sum(r["recovered_labels"] for r in recs) == len(stored) and recs[0]["attempts"] >= 2
    finally:
        la.stop()
