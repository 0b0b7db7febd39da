"""`trend plot` draws success (mean +- std over seeds) and the clean-label ratio from run folders."""

import json

from services.cli import main
from trend_core.runfolder import RunFolder


def _fake_run(path, name, seed, successes, clean):
    rf = RunFolder(path)
    (path / "config.json").write_text(json.dumps({"run": name, "train": {"seed": seed}}))
    for i, (s, c) in enumerate(zip(successes, clean, strict=True)):
        rf.log("eval", env_steps=1000 * i, success_rate=s, mean_return=0.0)
        rf.log("reward", env_steps=1000 * i, clean_ratio=c)


def test_plot_groups_seeds_and_reports_mean(tmp_path, capsys):
    _fake_run(tmp_path / "a0", "trend", 0, [0.0, 0.5, 1.0], [0.8, 0.9, 0.9])
    _fake_run(tmp_path / "a1", "trend", 1, [0.0, 0.5, 0.5], [0.8, 0.8, 0.9])
    _fake_run(tmp_path / "b0", "pebble", 0, [0.0, 0.0, 0.2], [0.6, 0.6, 0.6])
    out = tmp_path / "fig.png"
    assert main(["plot", str(tmp_path / "a0"), str(tmp_path / "a1"), str(tmp_path / "b0"), "--out", str(out)]) == 0
    res = json.loads(capsys.readouterr().out)
    assert out.stat().st_size > 10_000
    assert res["groups"]["trend"]["seeds"] == 2
    assert abs(res["groups"]["trend"]["final_success"] - 0.75) < 1e-9
    assert abs(res["groups"]["trend"]["final_success_std"] - 0.25) < 1e-9
    assert abs(res["groups"]["pebble"]["mean_clean_ratio"] - 0.6) < 1e-9


def test_a_run_evaluated_once_is_drawn_as_a_fixed_policy_level(tmp_path, capsys):
    _fake_run(tmp_path / "t", "trend", 0, [0.0, 0.5, 1.0], [0.8, 0.9, 0.9])
    for seed, succ in ((0, 0.4), (1, 0.6)):  # BC only: one evaluation, no labels
        rf = RunFolder(tmp_path / f"bc{seed}")
        (tmp_path / f"bc{seed}" / "config.json").write_text(json.dumps({"run": "bc", "train": {"seed": seed}}))
        rf.log("eval", env_steps=0, success_rate=succ, mean_return=0.0)
    assert main(["plot", str(tmp_path / "t"), str(tmp_path / "bc0"), str(tmp_path / "bc1"),
                 "--out", str(tmp_path / "fig.png")]) == 0
    groups = json.loads(capsys.readouterr().out)["groups"]
    assert groups["bc"]["fixed_policy"] and not groups["trend"]["fixed_policy"]
    assert abs(groups["bc"]["final_success"] - 0.5) < 1e-9 and groups["bc"]["mean_clean_ratio"] is None
