"""Learning benchmark: a grid of method x task x eps x seed on `trend train`, with a summary table
and the paper's figures (success vs env steps, mean +- std over seeds; clean-label ratio).

Methods (the paper's Figures 2, 3 and 5):
  trend         tri-teaching + demos + BC regulariser (TREND)
  pebble        no selection + demos + BC regulariser (PEBBLE+demo)
  rime          RIME's selector + demos + BC regulariser (RIME+demo)
  self          self-teaching + demos + BC regulariser (ablation)
  trend-nodemo  tri-teaching, no demos, no BC
  bc            BC pretraining on the demos only, no online RL
  oracle        SAC + BC on the simulator's true reward, no labels (the ceiling for any labeller)

    python bench/learn.py --quick                                   # < 1 minute, smoke-sized
    python bench/learn.py --protocol cpu                            # README's CPU protocol (~35 min)
    python bench/learn.py --protocol gpu                            # the paper's settings, for a GPU
"""

from __future__ import annotations

import argparse
import itertools
import json
import subprocess
import sys
import time
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import numpy as np
from _common import ROOT, emit

METHODS: dict[str, list[str]] = {
    "trend": ["reward.selector=tri", "bc.enabled=true"],
    "pebble": ["reward.selector=none", "bc.enabled=true"],
    "rime": ["reward.selector=rime", "bc.enabled=true"],
    "self": ["reward.selector=self", "bc.enabled=true"],
    "trend-nodemo": ["reward.selector=tri", "bc.enabled=false"],
    "bc": ["train.online=false"],
    "oracle": ["train.oracle_reward=true", "bc.enabled=true"],
}

PROTOCOLS = {
    # 2-core CPU: Button-Press, eps 0.4, 1 demo, 20k env steps. The first 5k act with the BC policy
    # (PEBBLE's first feedback also comes after 10k seed + unsupervised steps), then 200 queries every
    # 2.5k steps (1,200 labels). Choices for the short budget, applied to every method alike (see
    # README): SAC's initial temperature 0.01 instead of PEBBLE's 0.1, which at alpha_lr 1e-4 would keep
    # the entropy bonus above r_hat's scale for the whole run; fresh reward models every round, so
    # models do not select the pairs that confirm what they learned before; and co-teaching's keep-rate
    # warm-up (1 -> gamma over each round's first 10 epochs) so untrained models do not select at random.
    # (20 epochs with a 5-epoch warm-up trains on cleaner labels but did worse on success here: README.)
    # Batch 256 with bf16 autocast; two runs at a time, one torch thread each.
    "cpu": {"config": "configs/quickstart.toml", "tasks": ["button-press-v3"], "eps": [0.4], "seeds": [0, 1, 2],
            "methods": ["trend", "pebble", "bc"], "steps": 20_000, "parallel": 2, "final_episodes": 100,
            "set": ["train.torch_threads=1", "train.eval_every=2500", "sac.seed_steps=5000",
                    "reward.num_interact=2500", "reward.reward_batch=200", "reward.max_feedback=1200",
                    "sac.init_temperature=0.01", "reward.reinit_each_round=true", "reward.warmup_epochs=10"]},
    # The paper's settings as far as it states them (PEBBLE's otherwise): 1M steps, batch 512, fp32,
    # 100 queries every 5k steps; all three tasks and noise levels, five seeds.
    "gpu": {"config": "configs/button-press.toml", "tasks": ["button-press-v3", "drawer-open-v3", "hammer-v3"],
            "eps": [0.2, 0.3, 0.4], "seeds": [0, 1, 2, 3, 4], "methods": list(METHODS), "steps": 1_000_000,
            "parallel": 4, "final_episodes": 100, "set": ["train.device=cuda"]},
    "quick": {"config": "configs/quickstart.toml", "tasks": ["button-press-v3"], "eps": [0.4], "seeds": [0],
              "methods": ["trend", "pebble", "bc"], "steps": 1000, "parallel": 2, "final_episodes": 3,
              "set": ["train.torch_threads=1", "env.episode_length=250", "train.eval_every=500",
                      "train.eval_episodes=2", "sac.seed_steps=250", "reward.num_interact=250",
                      "reward.reward_batch=20",
                      "bc.pretrain_steps=200", "sac.batch_size=64"]},
}


def run_one(out: Path, config: str, method: str, task: str, eps: float, seed: int, steps: int,
            extra: list[str], final_episodes: int = 0) -> dict:
    run_dir = out / f"{method}_{task}_eps{eps:g}_s{seed}"
    sets = [f"run={method}", f"env.task={task}", f"teacher.eps={eps}", f"train.seed={seed}", *extra,
            *METHODS[method]]
    args = [sys.executable, "-m", "services.cli", "train", "-c", str(ROOT / config), "--run-dir", str(run_dir),
            "--steps", str(steps), "--no-progress"]
    for s in sets:
        args += ["--set", s]
    t0 = time.time()
    with open(out / f"{run_dir.name}.log", "wb") as log:
        rc = subprocess.run(args, cwd=ROOT, stdout=log, stderr=subprocess.STDOUT).returncode
    reeval = final_reeval(run_dir, final_episodes) if rc == 0 and final_episodes else None
    return {"method": method, "task": task, "eps": eps, "seed": seed, "run_dir": str(run_dir), "rc": rc,
            "wall_s": time.time() - t0, "final_reeval": reeval}


def final_reeval(run_dir: Path, episodes: int) -> float | None:
    """The final policy's success on ``episodes`` fresh episodes (`trend eval`): the run's own last
    evaluation has only ``train.eval_episodes`` (10 on the CPU protocol, a standard error of ~15 points)."""
    from trend_core.runfolder import RunFolder

    ckpt = RunFolder(run_dir).latest_checkpoint()
    if ckpt is None:
        return None
    res = subprocess.run([sys.executable, "-m", "services.cli", "eval", str(ckpt), "--episodes", str(episodes),
                          "--threads", "1"], cwd=ROOT, capture_output=True, text=True)
    if res.returncode != 0:
        print(f"trend eval failed on {ckpt}: {res.stderr.strip()[-500:]}", file=sys.stderr)
        return None
    return float(json.loads(res.stdout.strip().splitlines()[-1])["success_rate"])


def _mean(values) -> float | None:
    """Mean over the runs that have the figure (None where none has it)."""
    xs = [v for v in values if v is not None]
    return float(np.mean(xs)) if xs else None


def summarise(run: dict, budgets: list[int]) -> dict:
    from services.plot import load_run

    data = load_run(Path(run["run_dir"]))
    ev = data["eval"]
    steps = np.array([s for s, _ in ev], float)
    succ = np.array([v for _, v in ev], float)
    at = {str(b): float(succ[steps <= b][-1]) if (steps <= b).any() else None for b in budgets}
    auc = float(np.trapezoid(succ, steps) / (steps[-1] - steps[0])) if len(steps) > 1 else (float(succ[0]) if len(
        succ) else None)
    clean = [c for _, c in data["clean"]]
    clean_le = [c for _, c in data["clean_last_epoch"]]
    return {**run, "final_success": float(succ[-1]) if len(succ) else None, "success_at": at, "auc": auc,
            "clean_ratio": _mean(clean), "clean_ratio_last": float(clean[-1]) if clean else None,
            # the same, counting only each round's last epoch (the selection after its warm-up)
            "clean_ratio_last_epoch": _mean(clean_le)}


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--protocol", choices=list(PROTOCOLS), default="cpu")
    p.add_argument("--quick", action="store_true", help="the 'quick' protocol (a smoke-sized grid)")
    p.add_argument("--methods", nargs="+", choices=list(METHODS))
    p.add_argument("--seeds", nargs="+", type=int)
    p.add_argument("--steps", type=int)
    p.add_argument("--parallel", type=int)
    p.add_argument("--out", default=None)
    p.add_argument("--final-episodes", type=int,
                   help="re-evaluate each run's final policy on this many fresh episodes (0: off)")
    p.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                   help="extra config override for every run (after the protocol's own)")
    args = p.parse_args()
    proto = dict(PROTOCOLS["quick" if args.quick else args.protocol])
    for k in ("methods", "seeds", "steps", "parallel", "final_episodes"):
        if getattr(args, k) is not None:
            proto[k] = getattr(args, k)
    if proto["final_episodes"] < 0:
        p.error(f"--final-episodes must be 0 or more (got {proto['final_episodes']})")
    proto["set"] = [*proto["set"], *args.set]
    out = Path(args.out or ROOT / "runs" / f"learn_{'quick' if args.quick else args.protocol}")
    out.mkdir(parents=True, exist_ok=True)
    grid = list(itertools.product(proto["methods"], proto["tasks"], proto["eps"], proto["seeds"]))
    t0 = time.time()
    with ThreadPoolExecutor(proto["parallel"]) as pool:
        runs = list(pool.map(lambda g: run_one(out, proto["config"], *g, proto["steps"], proto["set"],
                                               proto["final_episodes"]), grid))
    failed = [r for r in runs if r["rc"] != 0]
    if failed:
        print(f"{len(failed)} runs failed: see {out}/*.log", file=sys.stderr)
    budgets = [proto["steps"] // 4, proto["steps"] // 2, proto["steps"]]
    rows = [summarise(r, budgets) for r in runs if r["rc"] == 0]
    table: dict[str, dict] = {}
    for (m, t, e), group in itertools.groupby(sorted(rows, key=lambda r: (r["method"], r["task"], r["eps"])),
                                              key=lambda r: (r["method"], r["task"], r["eps"])):
        g = list(group)
        fs = [r["final_success"] for r in g if r["final_success"] is not None]
        fr = [r["final_reeval"] for r in g if r["final_reeval"] is not None]
        table.setdefault(t, {}).setdefault(f"{e:g}", {})[m] = {
            "seeds": [r["seed"] for r in g], "final_success": fs, "final_success_mean": _mean(fs),
            "final_success_std": float(np.std(fs)) if fs else None,
            # the final policy on final_episodes fresh episodes (None where off)
            "final_reeval": fr, "final_reeval_mean": _mean(fr), "final_reeval_std": float(np.std(fr)) if fr else None,
            "auc_mean": _mean(r["auc"] for r in g),
            "success_at_mean": {b: _mean(r["success_at"][b] for r in g) for b in map(str, budgets)},
            **{f"{k}_mean": _mean(r[k] for r in g)
               for k in ("clean_ratio", "clean_ratio_last", "clean_ratio_last_epoch")}}
    print(f"\n{'task':16s} {'eps':4s} {'method':13s} {'final success':>16s} {'re-evaluated':>14s} {'AUC':>6s} "
          f"{'clean':>6s}")
    for t, per_eps in table.items():
        for e, per_m in per_eps.items():
            for m, v in per_m.items():
                fs = f"{100 * v['final_success_mean']:.0f}% ± {100 * v['final_success_std']:.0f}" \
                    if v["final_success_mean"] is not None else "-"
                cr = f"{100 * v['clean_ratio_mean']:.0f}%" if v["clean_ratio_mean"] is not None else "-"
                rv = f"{100 * v['final_reeval_mean']:.0f}% ± {100 * v['final_reeval_std']:.0f}" \
                    if v["final_reeval_mean"] is not None else "-"
                print(f"{t:16s} {e:4s} {m:13s} {fs:>16s} {rv:>14s} {100 * v['auc_mean']:5.0f}% {cr:>6s}")
    from services.plot import plot_runs

    for t in proto["tasks"]:
        for e in proto["eps"]:
            dirs = [Path(r["run_dir"]) for r in rows if r["task"] == t and r["eps"] == e]
            if dirs:
                plot_runs(dirs, out / f"{t}_eps{e:g}.png", group_by="run")
    emit({"bench": "learn", "protocol": "quick" if args.quick else args.protocol, "steps": proto["steps"],
          "wall_s": time.time() - t0, "failed_runs": len(failed),
          "ratio_trend_vs_pebble": trend_vs_pebble(table, "final_success_mean"),
          "ratio_trend_vs_pebble_reeval": trend_vs_pebble(table, "final_reeval_mean"),
          "final_episodes": proto["final_episodes"], "table": table})


def trend_vs_pebble(table: dict, key: str) -> dict[str, float | None]:
    """The ratio against the baseline of the same run: TREND's figure over PEBBLE+demo's, per task and eps."""
    out = {}
    for t, per_eps in table.items():
        for e, m in per_eps.items():
            if "trend" in m and "pebble" in m:
                num, den = m["trend"][key], m["pebble"][key]
                out[f"{t}/eps{e}"] = num / den if num is not None and den else None
    return out


if __name__ == "__main__":
    main()
