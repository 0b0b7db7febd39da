"""`trend up --set` reaches every process: the launcher resolves file + environment + --set once,
writes it to the run folder, and each child runs with it (proved by what each child did)."""

from __future__ import annotations

import json
import os
import sqlite3
import subprocess
import sys
from collections import Counter
from pathlib import Path

import pytest

from services.bus import trend_pb2 as pb
from services.labeller.store import true_preference
from tests.svc_helpers import metrics, status, write_config

pytestmark = pytest.mark.slow
ROOT = Path(__file__).resolve().parents[1]


def test_trend_up_set_keys_take_effect_in_learner_labeller_and_actor(tmp_path):
    conf = write_config(tmp_path / "c.toml", steps=500, label_timeout=30)
    run = tmp_path / "run"
    # The environment says eps = 0 (every label right); --set says 1 (every label flipped) and wins.
    env = {**os.environ, "MUJOCO_GL": "egl", "TREND_TEACHER__EPS": "0.0"}
    cmd = [sys.executable, "-m", "services.cli", "up", "-c", str(conf), "--run-dir", str(run), "--actors", "1",
           "--steps", "500", "--no-progress",
           "--set", "query.per_round=7",              # the learner asks 7 queries a round (the file says 20)
           "--set", "teacher.eps=1.0",                # the labeller flips every label
           "--set", "actor.record_physics=false",     # actors send no physics state
           "--set", "reward.backprop_selected_only=true"]  # rounds backpropagate the selected pairs only
    r = subprocess.run(cmd, cwd=ROOT, env=env, capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stderr[-2000:]
    assert status(run)["done"]

    with sqlite3.connect(run / "labeller" / "labels.sqlite3") as c:
        rounds = Counter(rnd for (rnd,) in c.execute("SELECT round FROM queries"))
        rows = c.execute("SELECT q.payload, l.choice FROM labels l JOIN queries q ON q.id = l.query_id").fetchall()
    # learner: every round asked exactly 7 queries
    assert len(rounds) >= 2 and set(rounds.values()) == {7}, rounds
    # labeller: eps = 1 turns every label against the larger true return
    decided = [(true_preference(p), ch) for p, ch in rows if true_preference(p) is not None]
    assert len(decided) >= 7
    assert all(ch == (pb.PreferenceLabel.FIRST if pref == 1.0 else pb.PreferenceLabel.SECOND)
               for pref, ch in decided)
    # learner: its reward rounds forwarded with gradients only (about) the pairs tri-teaching kept
    reward_rounds = metrics(run, "reward")
    assert len(reward_rounds) >= 2
    assert all(r["selected_frac"] <= r["reward_grad_frac"] < 1.0 for r in reward_rounds), reward_rounds
    # actor: the segments it published carry no physics
    for payload, _ in rows:
        q = pb.PreferenceQuery()
        q.ParseFromString(payload)
        assert not q.seg0.HasField("physics") or not q.seg0.physics.f64

    # the resolved config in the run folder, and each process's own record of what it ran with
    resolved = json.loads((run / "config.resolved.json").read_text())
    assert resolved["teacher"]["eps"] == 1.0 and resolved["query"]["per_round"] == 7
    for name in ("learner", "labeller", "actor-0", "eval-0"):
        eff = json.loads((run / "config" / f"{name}.json").read_text())
        assert (eff["teacher"]["eps"], eff["query"]["per_round"], eff["actor"]["record_physics"],
                eff["reward"]["backprop_selected_only"]) == (1.0, 7, False, True)
    assert json.loads((run / "config" / "eval-0.json").read_text())["actor"]["role"] == "eval"


def test_trend_up_rejects_a_bad_set_value_before_starting_anything(tmp_path):
    conf = write_config(tmp_path / "c.toml")
    run = tmp_path / "run"
    r = subprocess.run([sys.executable, "-m", "services.cli", "up", "-c", str(conf), "--run-dir", str(run),
                        "--set", "teacher.eps=2"], cwd=ROOT, capture_output=True, text=True, timeout=60)
    assert r.returncode == 2 and "teacher.eps" in r.stderr
    assert not (run / "logs").exists()
