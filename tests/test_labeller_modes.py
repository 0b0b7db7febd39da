"""One labeller, switched between scripted and vlm mode by config alone, labels a learner's queries."""

from __future__ import annotations

import json
import socket
import sqlite3
import subprocess
import sys
from pathlib import Path

import pytest

from services.bus import trend_pb2 as pb
from services.launcher import Launcher
from tests.fake_gemini import FakeGemini
from tests.human_helpers import true_returns
from tests.svc_helpers import status, write_config

pytestmark = pytest.mark.slow
ROOT = Path(__file__).resolve().parents[1]


def _port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@pytest.mark.parametrize("mode", ["scripted", "vlm"])
def test_same_labeller_in_scripted_or_vlm_mode_labels_learner_queries(tmp_path, mode):
    fake = FakeGemini(answer="1")
    base = fake.start(_port())
    env = {"MUJOCO_GL": "egl", "TREND_LABELLER__MODE": mode}
    if mode == "vlm":
        env.update({"TREND_LABELLER__VLM__MODEL": "fake-model", "TREND_LABELLER__VLM__BASE_URL": json.dumps(base),
                    "GEMINI_API_KEY": "k-123", "TREND_LABELLER__VLM__RENDER_SIZE": "96",
                    "TREND_LABELLER__VLM__IMAGE_SIZE": "64"})
    conf = write_config(tmp_path / "c.toml", steps=600, label_timeout=20)
    la = Launcher(str(conf), tmp_path / "run", actors=1, steps=600, extra_env=env)
    try:
        assert la.run(display=False, max_wall_s=240) == 0
    finally:
        fake.stop()
    st = status(la.run_dir)
    assert st["done"] and st["labels"] > 0 and st["reward_rounds"] >= 2
    with sqlite3.connect(la.run_dir / "labeller" / "labels.sqlite3") as c:
        sources = {r[0] for r in c.execute("SELECT DISTINCT source FROM labels")}
    assert sources == ({"scripted"} if mode == "scripted" else {"vlm:fake-model"})
    with sqlite3.connect(la.run_dir / "labeller" / "labels.sqlite3") as c:
        stored = c.execute("SELECT COUNT(*) FROM labels").fetchone()[0]
        assert c.execute("SELECT COUNT(*) FROM queries WHERE status='failed'").fetchone()[0] == 0
    assert stored >= st["labels"]  # the learner holds what arrived before it finished
    if mode == "vlm":
        lab = json.loads((la.run_dir / "labeller" / "status.json").read_text())
        # two-stage: a describe and an answer request per answered query (identical image pairs are
        # answered from the cache), each request with both rendered frames
        assert len(fake.requests) == 2 * (stored - lab["counters"].get("vlm:cache_hit", 0))
        assert all(sum("inline_data" in p or "inlineData" in p for p in FakeGemini.parts(r)) == 2
                   for r in fake.requests)
        with sqlite3.connect(la.run_dir / "labeller" / "vlm.sqlite3") as c:
            assert c.execute("SELECT COUNT(*) FROM vlm_requests WHERE outcome='ok'").fetchone()[0] == len(fake.requests)
        assert b"k-123" not in (la.run_dir / "labeller" / "vlm.sqlite3").read_bytes()
        assert "k-123" not in (la.run_dir / "logs" / "labeller.log").read_text()
    # the accuracy script reads the same store
    r = subprocess.run([sys.executable, str(ROOT / "bench" / "vlm_accuracy.py"),
                        str(la.run_dir / "labeller" / "labels.sqlite3")], capture_output=True, text=True, cwd=ROOT)
    out = json.loads(r.stdout.strip().splitlines()[-1])
    # the accuracy recomputed here from the stored queries' true returns
    with sqlite3.connect(la.run_dir / "labeller" / "labels.sqlite3") as c:
        rows = c.execute("SELECT l.choice, q.payload FROM labels l JOIN queries q ON q.id = l.query_id").fetchall()
    decided = correct = 0
    for choice, payload in rows:
        q = pb.PreferenceQuery()
        q.ParseFromString(payload)
        r0, r1 = true_returns(q)
        if r0 != r1 and choice != pb.PreferenceLabel.NO_PREFERENCE:
            decided += 1
            correct += int((choice == pb.PreferenceLabel.SECOND) == (r1 > r0))
    assert out["labels_checked"] == stored and decided > 0 and out["accuracy"] == pytest.approx(correct / decided)
    if mode == "scripted":
        assert 0.4 < out["accuracy"] < 0.8  # eps = 0.4 flips (and ties never flip)
    else:  # the fake always answered "1": every label prefers sigma_1
        assert {choice for choice, _ in rows} == {pb.PreferenceLabel.SECOND}
