"""Tools that re-read a finished run: `trend eval` (its policy on fresh episodes) and
`bench/denoise.py --replay` (its reward rounds retraced on its own label stream)."""

import json
import subprocess
import sys
from pathlib import Path

import pytest
import torch

from services.cli import main
from trend_core.config import load_config
from trend_core.driver import Trainer
from trend_core.envs import MetaWorldEnv
from trend_core.evaluation import evaluate, evaluate_checkpoint
from trend_core.learner import TrendLearner
from trend_core.runfolder import RunFolder

ROOT = Path(__file__).resolve().parents[1]

TINY = {
    "env": {"episode_length": 100},
    "reward": {"hidden": 32, "segment_length": 20, "epochs": 4, "reinit_each_round": True, "batch_size": 16},
    "query": {"interval_steps": 100, "per_round": 20, "budget": 80},
    "selection": {"keep_rate_warmup_epochs": 2},
    "sac": {"batch_size": 32, "hidden": 32, "seed_steps": 100},
    "bc": {"pretrain_steps": 30},
    "train": {"total_steps": 500, "eval_every": 500, "eval_episodes": 1, "checkpoint_every": 500,
              "torch_threads": 1, "seed": 3},
}


@pytest.fixture(scope="module")
def finished_run(tmp_path_factory):
    run = tmp_path_factory.mktemp("run")
    cfg = load_config(environ={}, overrides=json.loads(json.dumps(TINY)))
    trainer = Trainer(cfg, run, progress=False)
    trainer.train()
    trainer.close()
    return run, cfg, RunFolder(run).latest_checkpoint()


def test_eval_scores_the_checkpoints_policy_not_a_fresh_one(finished_run):
    run, cfg, ckpt = finished_run
    res = evaluate_checkpoint(ckpt, episodes=3, seed=11)
    assert res["env_steps"] == 500 and res["episodes"] == 3 and res["env_seed"] == 11

    def score(load: bool) -> float:
        env = MetaWorldEnv(cfg.env.task, 11, cfg.env.episode_length)
        learner = TrendLearner(cfg, env.obs_dim, env.act_dim, None, torch.device("cpu"))
        if load:
            learner.sac.load_state_dict(RunFolder.load_checkpoint(ckpt)["learner"]["sac"])
        out = evaluate(learner, env, 3)["mean_return"]
        env.close()
        return out

    assert res["mean_return"] == pytest.approx(score(load=True), abs=1e-9)
    assert res["mean_return"] != pytest.approx(score(load=False), abs=1e-6)


def test_eval_reads_service_checkpoints_with_extra_sections(finished_run, tmp_path):
    _, _, ckpt = finished_run
    ck = RunFolder.load_checkpoint(ckpt)
    ck["config"]["bus"] = {"mode": "peer"}  # the learner service's config carries sections of its own
    svc = tmp_path / "svc.pt"
    torch.save(ck, svc)
    assert evaluate_checkpoint(svc, 2, seed=11) == {**evaluate_checkpoint(ckpt, 2, seed=11), "checkpoint": str(svc)}


def test_eval_cli_prints_one_json_line_per_checkpoint_and_rejects_bad_input(finished_run, capsys, tmp_path):
    _, _, ckpt = finished_run
    assert main(["eval", str(ckpt), str(ckpt), "--episodes", "1", "--seed", "5"]) == 0
    lines = [json.loads(x) for x in capsys.readouterr().out.strip().splitlines()]
    assert len(lines) == 2 and lines[0] == lines[1] and 0.0 <= lines[0]["success_rate"] <= 1.0
    assert main(["eval", str(tmp_path / "missing.pt")]) == 2
    assert "no such checkpoint" in capsys.readouterr().err
    assert main(["eval", str(ckpt), "--episodes", "0"]) == 2
    junk = tmp_path / "junk.pt"
    junk.write_bytes(b"not a checkpoint")
    capsys.readouterr()
    assert main(["eval", str(junk)]) == 2
    assert "is not a TREND checkpoint" in capsys.readouterr().err


def _denoise(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, str(ROOT / "bench" / "denoise.py"), *args], cwd=ROOT,
                          capture_output=True, text=True, timeout=300)


def test_replay_with_the_runs_settings_retraces_its_rounds_exactly(finished_run):
    run, _, ckpt = finished_run
    online = [r["clean_ratio"] for r in RunFolder(run).read_metrics("reward")]
    assert len(online) == 4  # 80 labels in rounds of 20
    res = _denoise("--checkpoint", str(ckpt), "--replay", "--variants", "tri", "none", "--seeds", "1",
                   "--threads", "1")
    assert res.returncode == 0, res.stderr
    out = json.loads(res.stdout.strip().splitlines()[-1])
    assert out["replay"] and out["pairs"] == 80
    assert out["variants"]["tri"]["round_clean_ratio"] == pytest.approx(online, abs=1e-4)
    # A selector the run did not use gives its own figures; no selection trains on every label.
    none = out["variants"]["none"]["round_clean_ratio"]
    assert none != pytest.approx(online, abs=1e-4)
    assert none[-1] == pytest.approx(1 - out["label_noise"], abs=1e-4)


def test_replay_of_a_demo_pairs_run_retraces_its_rounds_with_the_pairs_where_the_run_had_them(tmp_path):
    overrides = json.loads(json.dumps(TINY))
    overrides["reward"]["demo_pairs"] = 6
    cfg = load_config(environ={}, overrides=overrides)
    trainer = Trainer(cfg, tmp_path, progress=False)
    trainer.train()
    trainer.close()
    online = RunFolder(tmp_path).read_metrics("reward")
    assert [r["demo_pairs_total"] for r in online] == [6, 12, 18, 24]
    res = _denoise("--checkpoint", str(RunFolder(tmp_path).latest_checkpoint()), "--replay", "--variants", "tri",
                   "--seeds", "1", "--threads", "1")
    assert res.returncode == 0, res.stderr
    out = json.loads(res.stdout.strip().splitlines()[-1])
    assert (out["pairs"], out["demo_pairs"]) == (80, 24)
    assert out["variants"]["tri"]["round_clean_ratio"] == pytest.approx([r["clean_ratio"] for r in online], abs=1e-4)


def test_replay_and_set_are_refused_without_a_checkpoint_and_bad_keys_named():
    res = _denoise("--replay")
    assert res.returncode == 2 and "need --checkpoint" in res.stderr
    res = _denoise("--checkpoint", __file__, "--set", "no_such_key=1")
    assert res.returncode == 2 and "no_such_key" in res.stderr
