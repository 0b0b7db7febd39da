"""``trend train`` end to end on tiny settings, and exact resumption from a checkpoint."""

import json
import shutil

import numpy as np
import pytest

from services.cli import main
from tests.train_helpers import write_tiny_train_config
from trend_core.config import load_config
from trend_core.driver import Trainer
from trend_core.runfolder import RunFolder

TINY = {
    "env": {"episode_length": 100},
    "reward": {"hidden": 32, "segment_length": 20, "epochs": 3},
    "query": {"interval_steps": 200, "per_round": 20, "budget": 200},
    "sac": {"batch_size": 32, "hidden": 32, "seed_steps": 100},
    "bc": {"pretrain_steps": 30},
    "train": {"total_steps": 400, "eval_every": 200, "eval_episodes": 1, "checkpoint_every": 200,
              "torch_threads": 1},
}


def _cfg(compile_: bool = False, **train):
    over = json.loads(json.dumps(TINY))
    over["train"].update(train)
    over["sac"]["compile"] = compile_
    return load_config(environ={}, overrides=over)


def test_trend_train_cli_finishes_and_writes_metrics_and_a_checkpoint(tmp_path, capsys):
    cfg = write_tiny_train_config(tmp_path / "tiny.toml", query={"interval_steps": 200}, bc={"pretrain_steps": 20},
                                  train={"eval_every": 200, "checkpoint_every": 200})
    run = tmp_path / "run"
    assert main(["train", "-c", str(cfg), "--run-dir", str(run), "--steps", "300", "--no-progress"]) == 0
    summary = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    # rounds at 100 (end of seed steps) and none at 300, the very end: 20 labels
    assert summary["env_steps"] == 300 and summary["labels"] == 20 and summary["updates"] == 200
    folder = RunFolder(run)
    kinds = {r["kind"] for r in folder.read_metrics()}
    assert {"bc_pretrain", "eval", "reward", "train"} <= kinds
    rounds = folder.read_metrics("reward")
    assert all(0 <= r["clean_ratio"] <= 1 and 0 <= r["clean_ratio_last_epoch"] <= 1 for r in rounds)
    assert folder.latest_checkpoint() is not None
    assert (run / "eval.csv").read_text().startswith("env_steps,success_rate,mean_return")
    # Before the first round there is no learned reward to score an evaluation with; after it there is.
    evals = folder.read_metrics("eval")
    assert "mean_r_hat_return" not in evals[0] and np.isfinite(evals[-1]["mean_r_hat_return"])
    assert json.loads((run / "config.json").read_text())["query"]["interval_steps"] == 200
    # One timing row per checkpoint (200, and the final one at 300): the loop's phases, which add up to
    # the interval's wall time, and the phases this run went through each took time.
    timing = folder.read_metrics("timing")
    assert [r["env_steps"] for r in timing] == [200, 300]
    phases = ("bc_pretrain_s", "update_s", "reward_s", "eval_s", "checkpoint_s", "other_s")
    for r in timing:
        assert all(r[k] >= 0 for k in phases)
        assert sum(r[k] for k in phases) == pytest.approx(r["wall_s"])
    assert timing[0]["bc_pretrain_s"] > 0 and timing[1]["bc_pretrain_s"] == 0
    assert all(sum(r[k] for r in timing) > 0 for k in ("update_s", "reward_s", "eval_s", "checkpoint_s"))


@pytest.mark.slow
@pytest.mark.parametrize("compiled", [False, True], ids=["eager", "compiled"])
def test_restored_checkpoint_continues_with_identical_actions_and_losses(tmp_path, compiled):
    straight = Trainer(_cfg(compiled), tmp_path / "straight", progress=False)
    straight.train()
    straight.close()
    assert straight.learner.sac._actor_loss_fn.state == ("compiled" if compiled else "eager")

    # A second run stopped at 200 steps, then resumed in a fresh Trainer up to 400.
    half = Trainer(_cfg(compiled, total_steps=200), tmp_path / "resumed", progress=False)
    half.train()
    half.close()
    ckpts = sorted((tmp_path / "resumed" / "checkpoints").glob("*.pt"))
    assert ckpts[-1].name == "ckpt_000000200.pt"
    resumed = Trainer(_cfg(compiled), tmp_path / "resumed", progress=False)
    resumed.train(resume=True)
    resumed.close()

    def after(run, kind):
        return [{k: v for k, v in r.items() if k != "time"}
                for r in RunFolder(tmp_path / run).read_metrics(kind) if r["env_steps"] > 200]

    for kind in ("train", "reward", "eval"):
        a, b = after("straight", kind), after("resumed", kind)
        assert a and a == b, kind
    assert any("critic_loss" in r for r in after("straight", "train"))


class _Killed(Exception):
    pass


def kill_and_resume(cfg, run_dir, at: int = 300) -> None:
    """Train ``cfg()`` into ``run_dir``, kill the run once it has taken ``at`` env steps, then resume
    it to the end from its last checkpoint."""
    killed = Trainer(cfg(), run_dir, progress=False)

    def kill(_action):
        if killed.learner.env_steps >= at:
            raise _Killed
    with pytest.raises(_Killed):
        killed.train(on_step=kill)
    killed.close()
    resumed = Trainer(cfg(), run_dir, progress=False)
    resumed.train(resume=True)
    resumed.close()


def test_a_run_killed_after_a_checkpoint_resumes_without_a_second_checkpoint_or_evaluation(tmp_path):
    """Killed between two checkpoints and resumed, a run has the same checkpoints and the same
    evaluations, once each, as the run that never stopped."""
    def cfg():
        return _cfg(total_steps=600, checkpoint_keep=10)

    straight = Trainer(cfg(), tmp_path / "straight", progress=False)
    straight.train()
    straight.close()
    kill_and_resume(cfg, tmp_path / "killed")

    def ckpts(run):
        return sorted(p.name for p in (tmp_path / run / "checkpoints").glob("*.pt"))

    def rows(run, kind):
        return [{k: v for k, v in r.items() if k != "time"} for r in RunFolder(tmp_path / run).read_metrics(kind)]

    assert ckpts("straight") == ckpts("killed") == [f"ckpt_{n:09d}.pt" for n in (200, 400, 600)]
    assert [r["env_steps"] for r in rows("killed", "eval")] == [0, 200, 400, 600]
    assert rows("killed", "eval") == rows("straight", "eval")
    assert [r["env_steps"] for r in rows("killed", "resumed")] == [200]


def test_a_run_resumed_on_another_instruction_set_says_so_and_keeps_the_old_record(tmp_path):
    """The run's config.json names the machine it started on; a resume on a CPU whose kernels use
    another instruction set (an fp32 run's bits depend on it) is named in the resumed record."""
    run = tmp_path / "r"
    t = Trainer(_cfg(total_steps=200), run, progress=False)
    t.train()
    t.close()
    doc = json.loads((run / "config.json").read_text())
    isa = doc["provenance"]["device"]["isa"]
    doc["provenance"]["device"]["isa"] = "AVX512_ELSEWHERE"
    (run / "config.json").write_text(json.dumps(doc))
    with pytest.warns(UserWarning, match="resumed on another machine.*AVX512_ELSEWHERE -> "):
        again = Trainer(_cfg(total_steps=300), run, progress=False)
        again.train()
        again.close()
    assert RunFolder(run).read_metrics("resumed")[-1]["changed"] == ["train.total_steps", "machine.isa"]
    assert json.loads((run / "config.json").read_text())["provenance"]["device"]["isa"] == isa
    kept = json.loads((run / "config.before_200.json").read_text())
    assert kept["provenance"]["device"]["isa"] == "AVX512_ELSEWHERE"


def test_resume_keeps_every_label(tmp_path):
    t = Trainer(_cfg(total_steps=300), tmp_path / "r", progress=False)
    t.train()
    labels = len(t.learner.prefs)
    t.close()
    back = Trainer(_cfg(total_steps=300), tmp_path / "r", progress=False)
    assert back.resume()
    assert len(back.learner.prefs) == labels > 0
    back.close()


def test_fresh_run_clears_an_old_one(tmp_path):
    run = tmp_path / "r"
    Trainer(_cfg(total_steps=200), run, progress=False).train()
    shutil.copy(run / "metrics.jsonl", tmp_path / "old.jsonl")
    Trainer(_cfg(total_steps=200), run, progress=False).train(resume=False)
    assert len(RunFolder(run).read_metrics("bc_pretrain")) == 1


def test_a_run_resumed_with_changed_settings_names_them_and_keeps_the_old_config(tmp_path):
    run = tmp_path / "r"
    t = Trainer(_cfg(total_steps=200), run, progress=False)
    t.train()
    t.close()
    same = Trainer(_cfg(total_steps=300), run, progress=False)  # a longer budget only: total_steps differs
    same.train()
    same.close()
    changed = _cfg(total_steps=400)
    changed = changed.model_copy(update={"bc": changed.bc.model_copy(update={"prior_weight": 0.5})})
    t = Trainer(changed, run, progress=False)
    t.train()
    t.close()
    records = RunFolder(run).read_metrics("resumed")
    assert [r["env_steps"] for r in records] == [200, 300]
    assert records[0]["changed"] == ["train.total_steps"]
    assert records[1]["changed"] == ["bc.prior_weight", "train.total_steps"]
    assert json.loads((run / "config.json").read_text())["bc"]["prior_weight"] == 0.5
    assert json.loads((run / "config.before_300.json").read_text())["bc"]["prior_weight"] == 0.0
    assert json.loads((run / "config.before_200.json").read_text())["train"]["total_steps"] == 200
    Trainer(_cfg(total_steps=200), run, progress=False).train(resume=False)  # starting over forgets them
    assert not list(run.glob("config.before_*.json"))
