"""bench/learn.py reuses a finished run only when it ran with the settings asked for now, also when
its record was written before config keys were renamed or new (off-by-default) options added."""

import json
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "bench"))

import learn  # noqa: E402

SETS = ["run=oracle", "env.task=button-press-v3", "teacher.eps=0.4", "train.seed=1",
        *learn.PROTOCOLS["oracle-calib"]["set"], *learn.METHODS["oracle"]]
OLD_NAMES = {"query.interval_steps": "reward.num_interact", "query.per_round": "reward.reward_batch",
             "query.budget": "reward.max_feedback",
             "selection.keep_rate_warmup_epochs": "reward.warmup_epochs"}


def _old_spelling(sets: list[str]) -> list[str]:
    out = []
    for item in sets:
        key, _, value = item.partition("=")
        out.append(f"{OLD_NAMES.get(key, key)}={value}")
    return out


def _want(sets: list[str] = SETS) -> dict:
    return learn.resolved_config(ROOT / "configs" / "protocol-base.toml", sets, 100_000)


def test_a_record_of_old_command_arguments_matches_the_same_run_asked_for_today():
    args = ["train", "-c", "/elsewhere/configs/quickstart.toml", "--run-dir", "r", "--steps", "100000",
            "--no-progress"]
    for item in _old_spelling(SETS):
        args += ["--set", item]
    assert any(a.startswith("reward.num_interact=") for a in args)  # the record really is old-style
    assert learn.recorded_config({"rc": 0, "args": args}) == _want()
    other = [a if a != "train.seed=1" else "train.seed=2" for a in args]  # another seed: another run
    assert learn.recorded_config({"rc": 0, "args": other}) != _want()


def test_a_recorded_config_with_old_names_and_without_newer_options_matches():
    cfg = _want()
    old = {k: dict(v) if isinstance(v, dict) else v for k, v in cfg.items()}
    q, sel = old.pop("query"), old.pop("selection")
    old["reward"] |= {"num_interact": q.pop("interval_steps"), "reward_batch": q.pop("per_round"),
                      "max_feedback": q.pop("budget"), "selector": sel["method"],
                      "warmup_epochs": sel["keep_rate_warmup_epochs"]}
    old["query"] = q
    del old["sac"]["actor_delay_updates"], old["sac"]["reward_normalize"]  # options added later
    old["reward"]["normalize"] = "none"
    assert learn.recorded_config({"config": old}) == cfg
    old["reward"]["warmup_epochs"] = 3
    assert learn.recorded_config({"config": old}) != cfg


def test_a_one_evaluation_run_reports_its_re_evaluated_success_as_its_auc():
    """BC alone evaluates once (its policy never changes): no curve, so its AUC is the 100-episode
    re-evaluation, not the in-run figure from a few episodes; a run with a curve integrates it."""
    import json

    runs = ROOT / "bench" / "results" / "runs" / "learn_cpu-anchor"
    bc = runs / "bc_button-press-v3_eps0.4_s0"
    record = {**json.loads((bc / "bench_run.json").read_text()), "run_dir": str(bc)}
    assert record["final_reeval"] == 0.58
    assert learn.summarise(record, [])["auc"] == 0.58  # the in-run evaluation read 0.3
    oracle = runs / "oracle_button-press-v3_eps0.4_s0"
    record = {**json.loads((oracle / "bench_run.json").read_text()), "run_dir": str(oracle)}
    curve = learn.summarise(record, [])
    assert 0.0 < curve["auc"] < 1.0 and curve["auc"] != record["final_reeval"]


RUNS = ROOT / "bench" / "results" / "runs"


def _report(tmp_path: Path, protocol: str, *extra: str) -> dict:
    """bench/learn.py --report-only over the committed run folders, as a user runs it; its JSON."""
    import json
    import os
    import subprocess

    out = tmp_path / "report.json"
    subprocess.run([sys.executable, str(ROOT / "bench" / "learn.py"), "--protocol", protocol,
                    "--out", str(RUNS / f"learn_{protocol}"), "--report-only", *extra, "--json", str(out)],
                   cwd=ROOT, check=True, capture_output=True, timeout=300, env={**os.environ, "MUJOCO_GL": "egl"})
    return json.loads(out.read_text())


def _seeds(report: dict, method: str) -> list[int]:
    return sorted(r["seed"] for r in report["runs"] if r["method"] == method)


def test_a_report_fills_in_from_with_runs_only_what_its_own_folder_lacks(tmp_path):
    """--with-runs: cpu-anchor-r4's report takes the oracle and BC runs it shares with cpu-anchor
    from cpu-anchor's folder, and TREND seed 0 from its own (0.91), not cpu-anchor's (0.55)."""
    report = _report(tmp_path, "cpu-anchor-r4", "--with-runs", str(RUNS / "learn_cpu-anchor"))
    by = {(r["method"], r["seed"]): r for r in report["runs"]}
    assert by[("trend", 0)]["final_reeval"] == 0.91
    assert "learn_cpu-anchor-r4" in by[("trend", 0)]["run_dir"]
    assert _seeds(report, "bc") == [0, 1, 2, 3, 4]
    assert by[("oracle", 0)]["final_reeval"] == 1.0
    # the table lists each method's seeds in order, whichever folder each came from
    bc = report["table"]["button-press-v3"]["0.4"]["bc"]
    assert bc["seeds"] == [0, 1, 2, 3, 4]
    assert bc["final_reeval"] == [by[("bc", s)]["final_reeval"] for s in range(5)]


def test_with_methods_keeps_another_protocols_trend_runs_out_of_a_report(tmp_path):
    """cpu-anchor-r4-q200's folder holds TREND seeds 2-3 only; cpu-anchor's folder, which it borrows
    the oracle and BC from, also holds a TREND seed 0 of another protocol. --with-methods oracle bc
    keeps that one out; without it the report counts it as the protocol's seed 0."""
    borrow = ["--with-runs", str(RUNS / "learn_cpu-anchor")]
    assert 0 in _seeds(_report(tmp_path, "cpu-anchor-r4-q200", *borrow), "trend")
    kept = _report(tmp_path, "cpu-anchor-r4-q200", *borrow, "--with-methods", "oracle", "bc")
    assert _seeds(kept, "trend") == [2, 3]
    assert _seeds(kept, "bc") == [0, 1, 2, 3, 4]
    assert kept["summary"]["trend_minus_bc"]["seeds"] == [2, 3]


def test_a_resumed_runs_wall_time_counts_the_parts_before_its_resume():
    """A run killed at a checkpoint and resumed keeps the first part's rows up to that checkpoint;
    the part's span (rows at t = 100 .. 160 s) is added to the process that finished it."""
    rows = [{"kind": "bc_pretrain", "time": 100.0}, {"kind": "train", "time": 130.0},
            {"kind": "eval", "time": 160.0}, {"kind": "resumed", "time": 900.0},
            {"kind": "train", "time": 910.0}, {"kind": "eval", "time": 950.0}]
    assert learn.earlier_parts_s(rows) == 60.0
    assert learn.earlier_parts_s([r for r in rows if r["kind"] != "resumed"]) == 0.0


def test_a_runs_time_split_sums_its_timing_rows_phase_by_phase():
    """Each timing row covers the time since the one before; the split sums them (a resumed run's
    rows from both parts alike) and the fractions are each phase's share of the sum."""
    rows = [{"kind": "timing", "time": 1.0, "env_steps": 200, "update_s": 3.0, "reward_s": 5.0, "other_s": 2.0,
             "wall_s": 10.0},
            {"kind": "train", "time": 2.0}, {"kind": "resumed", "time": 3.0},
            {"kind": "timing", "time": 4.0, "env_steps": 400, "update_s": 7.0, "reward_s": 1.0, "other_s": 2.0,
             "wall_s": 10.0}]
    assert learn.time_split(rows) == {"update": 10.0, "reward": 6.0, "other": 4.0, "wall": 20.0}
    assert learn.time_fractions(learn.time_split(rows)) == {"update": 0.5, "reward": 0.3, "other": 0.2}
    assert learn.time_split([r for r in rows if r["kind"] != "timing"]) is None


def _protocol_sets(protocol: str, method: str, seed: int, eps: float = 0.4) -> list[str]:
    return learn.run_sets(method, "button-press-v3", eps, seed, learn.PROTOCOLS[protocol]["set"])


@pytest.mark.parametrize(("protocol", "trend_seeds"), [("cpu-anchor-r4-pess", 3), ("cpu-anchor-r4-fp", 3),
                                                       ("cpu-anchor-r4-fp-dp", 4), ("cpu-anchor-r4-fp-dpt", 2),
                                                       ("cpu-anchor-r4-fp-pink", 2), ("cpu-anchor-r4-fp-pink-pess", 5)])
def test_a_variant_protocols_committed_runs_ran_with_its_settings(protocol, trend_seeds):
    """The TREND seeds in learn_cpu-anchor-r4-pess/ and learn_cpu-anchor-r4-fp/ were started as
    cpu-anchor-r4 runs with --set sac.reward_pessimism=1.0 or --set bc.frozen_prior_weight=0.02
    (some from screens, some under the variant's own name); either way they are that variant's runs
    (a re-run with --protocol <variant> reads them back instead of training again), and not
    cpu-anchor-r4's. The frozen pull's oracle runs (the pull acts on the oracle's BC prior too) are
    checked the same way, and so are the demo-pairs runs (learn_cpu-anchor-r4-fp-dp/, seeds 0, 1, 3, 4)
    the tapered ones (learn_cpu-anchor-r4-fp-dpt/, seeds 3, 4) and the pink-noise ones (-pink on seeds
    3, 4; -pink-pess on 0-4, and its oracle on 3, 4: the noise acts on every method)."""
    assert len(list((RUNS / f"learn_{protocol}").glob("trend_*"))) >= trend_seeds
    for folder in sorted((RUNS / f"learn_{protocol}").glob("*_button-press-v3_*")):
        method, seed = folder.name.split("_")[0], int(folder.name.rsplit("_s", 1)[1])
        eps = float(folder.name.split("_eps", 1)[1].split("_", 1)[0])  # the noise studies run at 0.2 / 0.3 too
        recorded = learn.recorded_config(json.loads((folder / "bench_run.json").read_text()))
        assert recorded == _want(_protocol_sets(protocol, method, seed, eps))
        assert recorded != _want(_protocol_sets("cpu-anchor-r4", method, seed, eps))


def test_label_efficiency_counts_points_over_each_seeds_bc_and_the_labels_by_the_first_checkpoint_20_above():
    """The report's price of the labels: (final - that seed's BC) per 1,000 labels, and the labels
    trained on by the first re-evaluated checkpoint at least 20 points above that seed's BC."""
    def run(method, seed, final, labels=0, curve=None, schedule=None):
        return {"method": method, "task": "t", "eps": 0.4, "seed": seed, "final_reeval": final, "labels": labels,
                "reeval_curve": curve, "label_schedule": schedule}

    schedule = [[5000, 100], [7500, 200], [10000, 300], [20000, 700], [30000, 1100]]
    rows = [run("bc", 0, 0.50), run("bc", 1, 0.60),
            run("trend", 0, 0.80, 1000, [[10000, 0.55], [20000, 0.70], [30000, 0.80]], schedule),
            run("trend", 1, 0.70, 2000, [[10000, 0.79], [20000, 0.61]], schedule),
            run("trend", 2, 0.90, 1000)]  # no BC run for seed 2: left out
    eff = learn.label_efficiency(rows, "t", "trend")
    k = eff["points_over_bc_per_1k_labels"]
    assert k["seeds"] == [0, 1] and k["mean"] == pytest.approx((30 / 1 + 10 / 2) / 2)
    assert k["se"] == pytest.approx(abs(30 - 5) / 2)  # two seeds: std (ddof 1) / sqrt 2
    # seed 0 first reaches 0.70 (BC + 20) at 20k, by when it had 700 labels; seed 1 never reaches 0.80
    assert eff["labels_to_bc_plus_20"] == {"0": 700, "1": None}
    assert learn.label_efficiency(rows, "t", "pebble") is None
    assert learn.labels_by(schedule, 4999) == 0


def test_the_committed_pink_pess_report_holds_trends_label_efficiency(tmp_path):
    report = _report(tmp_path, "cpu-anchor-r4-fp-pink-pess", "--with-runs", str(RUNS / "learn_cpu-anchor"),
                     "--with-methods", "bc")
    eff = report["summary"]["label_efficiency"]["trend"]
    assert eff["points_over_bc_per_1k_labels"]["seeds"] == [0, 1, 2, 3, 4]
    # +18 points over BC on 3,800 labels
    assert eff["points_over_bc_per_1k_labels"]["mean"] == pytest.approx(18 / 3.8)
    assert set(eff["labels_to_bc_plus_20"]) == {"0", "1", "2", "3", "4"}


def _flat(d: dict, pre: str = "") -> dict:
    out = {}
    for k, v in d.items():
        out.update(_flat(v, f"{pre}{k}.") if isinstance(v, dict) else {f"{pre}{k}": v})
    return out


def test_the_quickstart_runs_the_best_cpu_protocols_trend_settings():
    """configs/quickstart.toml is the protocol whose five seeds the README reports
    (cpu-anchor-r4-fp-pink-pess), apart from what a user's machine and `trend up` change: the
    precision (bf16 where the CPU has it), reward rounds in the background, and fewer checkpoints."""
    quick = _flat(learn.resolved_config(ROOT / "configs" / "quickstart.toml", [], 100_000))
    proto = _flat(_want(_protocol_sets("cpu-anchor-r4-fp-pink-pess", "trend", 0)))
    differ = {k for k in set(quick) | set(proto) if quick.get(k) != proto.get(k)}
    assert differ <= {"reward.bf16", "sac.bf16", "learner.reward_training", "train.checkpoint_every",
                      "train.checkpoint_keep", "run"}, sorted(differ)
    assert quick["sac.noise_beta"] == 1 and quick["sac.reward_pessimism"] == 1.0
