"""A run folder survives its writer being killed with SIGKILL at a bad moment: mid-checkpoint (a
temp file is left) or mid-record (a torn last line in metrics.jsonl, read again on resume)."""

import json

from trend_core.runfolder import RunFolder


def test_the_next_checkpoint_removes_the_temp_file_a_killed_save_left(tmp_path):
    run = RunFolder(tmp_path)
    (run.ckpt_dir / "ckpt_000000100.tmp").write_bytes(b"")  # torch.save was cut short here
    run.save_checkpoint({"x": 1}, 200)
    assert sorted(p.name for p in run.ckpt_dir.iterdir()) == ["ckpt_000000200.pt"]
    assert RunFolder.load_checkpoint(run.latest_checkpoint()) == {"x": 1}


def test_a_resume_drops_a_record_torn_by_a_kill_and_keeps_the_rest(tmp_path):
    run = RunFolder(tmp_path)
    for step in (0, 100, 200):
        run.log("train", env_steps=step, episode_return=1.0)
    run.close()
    with open(tmp_path / "metrics.jsonl", "a") as f:
        f.write('{"kind": "train", "time": 1.0, "env_st')  # the killed writer's last, unfinished line
    resumed = RunFolder(tmp_path)
    resumed.truncate_metrics_after(100)
    lines = (tmp_path / "metrics.jsonl").read_text().splitlines()
    assert [json.loads(line)["env_steps"] for line in lines] == [0, 100]
    assert not list(tmp_path.glob("*.tmp"))


def test_a_resume_drops_an_eval_row_torn_by_a_kill_and_keeps_the_rest(tmp_path):
    run = RunFolder(tmp_path)
    for step in (100, 200):
        run.log("eval", env_steps=step, success_rate=0.5, mean_return=10.0)
    run.close()
    with open(tmp_path / "eval.csv", "a") as f:
        f.write("30")  # the killed writer's last, unfinished row
    RunFolder(tmp_path).truncate_metrics_after(1000)
    rows = (tmp_path / "eval.csv").read_text().splitlines()
    assert rows == ["env_steps,success_rate,mean_return", "100,0.5,10.0", "200,0.5,10.0"]
