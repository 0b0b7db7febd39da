"""One labeller, switched between scripted, Gemini and OpenAI-compatible VLM by config alone, labels a
learner's queries."""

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
from tests.fake_openai import FakeOpenAI
from tests.human_helpers import true_returns
from tests.svc_helpers import status, write_config

pytestmark = pytest.mark.slow
ROOT = Path(__file__).resolve().parents[1]


def _port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@pytest.mark.parametrize("mode", ["scripted", "gemini", "openai"])
def test_same_labeller_in_scripted_or_vlm_mode_labels_learner_queries(tmp_path, mode):
    fake = FakeOpenAI(answer="1") if mode == "openai" else FakeGemini(answer="1")
    base = fake.start(_port())
    # sync rounds in every mode (vlm defaults to async): the rounds below wait for the labels compared
    env = {"MUJOCO_GL": "egl", "TREND_LABELLER__MODE": "scripted" if mode == "scripted" else "vlm",
           "TREND_LEARNER__ROUNDS": "sync"}
    if mode != "scripted":  # the same keys for both VLM servers, but the backend and its key's variable
        env.update({"TREND_LABELLER__VLM__MODEL": "fake-model", "TREND_LABELLER__VLM__BASE_URL": json.dumps(base),
                    "TREND_LABELLER__VLM__RENDER_SIZE": "96", "TREND_LABELLER__VLM__IMAGE_SIZE": "64"})
    if mode == "gemini":
        env["GEMINI_API_KEY"] = "k-123"
    if mode == "openai":
        env.update({"TREND_LABELLER__VLM__BACKEND": "openai", "OPENAI_API_KEY": "k-123"})
    conf = write_config(tmp_path / "c.toml", steps=600, label_timeout=20)
    la = Launcher(str(conf), tmp_path / "run", actors=1, steps=600, extra_env=env)
    try:
        assert la.run(display=False, max_wall_s=360) == 0  # two cores shared with other runs: VLM mode is slower
    finally:
        fake.stop()
    st = status(la.run_dir)
    assert st["done"] and st["labels"] > 0 and st["reward_rounds"] >= 2
    with sqlite3.connect(la.run_dir / "labeller" / "labels.sqlite3") as c:
        sources = {r[0] for r in c.execute("SELECT DISTINCT source FROM labels")}
    assert sources == ({"scripted"} if mode == "scripted" else {"vlm:fake-model"})
    sdk = {"scripted": None, "gemini": "google-genai", "openai": "openai"}[mode]
    with sqlite3.connect(la.run_dir / "labeller" / "labels.sqlite3") as c:
        stored = c.execute("SELECT COUNT(*) FROM labels").fetchone()[0]
        assert c.execute("SELECT COUNT(*) FROM queries WHERE status='failed'").fetchone()[0] == 0
    assert stored >= st["labels"]  # the learner holds what arrived before it finished
    lab = json.loads((la.run_dir / "labeller" / "status.json").read_text())
    backend = "scripted" if sdk is None else f"vlm:fake-model@{sdk}"
    assert list(lab["accuracy_by_backend"]) == [backend]
    assert lab["accuracy_by_backend"][backend]["accuracy"] == lab["accuracy"]
    if mode != "scripted":
        lab = json.loads((la.run_dir / "labeller" / "status.json").read_text())
        # two-stage: a describe and an answer request per answered query (identical image pairs are
        # answered from the cache), each request with both rendered frames
        assert len(fake.requests) == 2 * (stored - lab["counters"].get("vlm:cache_hit", 0))
        if mode == "gemini":
            assert all(sum("inline_data" in p or "inlineData" in p for p in FakeGemini.parts(r)) == 2
                       for r in fake.requests)
        else:
            assert all(len(FakeOpenAI.images(r)) == 2 and r["headers"]["authorization"] == "Bearer k-123"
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
    assert out["accuracy_by_backend"][backend]["accuracy"] == pytest.approx(correct / decided)
    assert out["exhausted_queries"] == 0
    if mode == "scripted":
        assert 0.4 < out["accuracy"] < 0.8  # eps = 0.4 flips (and ties never flip)
    else:  # the fake always answered "1": every label prefers sigma_1
        assert {choice for choice, _ in rows} == {pb.PreferenceLabel.SECOND}
