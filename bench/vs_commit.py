"""Speed of this tree against an older commit, timed beside each other on the same machine.

The older commit is checked out as a git worktree; each measurement runs as a subprocess in one
tree, the two trees alternating (A B B A ...), so a drift in this machine's speed hits both alike.
Three measurements, each the median over the repeats, each reported as new / old time:

    reward round   one round of tri-teaching on 1,200 labelled pairs, 10 epochs, three models
    update         TrendLearner.update() at the CPU protocol's settings (batch 256)
    train          `trend train` at the CPU protocol's settings (bench/learn.py --protocol cpu-e20) for
                   --steps env steps: BC pretraining, the BC-policy seed steps, updates, reward
                   rounds, evaluations, checkpoints - the whole wall time of a run's first stretch

Each subprocess uses one torch thread (as the protocol's runs do). All three compute in the precision
``bf16 = "auto"`` picks on this machine (--precision): bf16 where the CPU has bf16 units, fp32 where a
bf16 matmul costs 6x fp32's. Numbers from this machine move
by 3x within an hour: only the ratios taken in the same run mean anything.

    python bench/vs_commit.py --base 6aafbf0 --quick
    python bench/vs_commit.py --base 6aafbf0
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
from _common import ROOT, emit

# Runs inside one tree (only APIs both trees have). Prints one JSON line.
PROBE_REWARD = r"""
import json, sys, time, numpy as np, torch
torch.set_num_threads(1)
from trend_core.config import RewardConfig, SelectionConfig
from trend_core.reward import RewardEnsemble
from trend_core.reward_training import PreferenceDataset, RewardTrainer
pairs, epochs, bf16 = int(sys.argv[1]), int(sys.argv[2]), sys.argv[3] == "1"
extra = json.loads(sys.argv[4]) if len(sys.argv) > 4 else {}  # reward options only the newer tree has
rng = np.random.default_rng(0)
obs = rng.standard_normal((pairs, 2, 50, 39)).astype(np.float32)
act = rng.uniform(-1, 1, (pairs, 2, 50, 4)).astype(np.float32)
w = rng.standard_normal(39).astype(np.float32)
truth = ((obs[:, 1] @ w).sum(1) > (obs[:, 0] @ w).sum(1)).astype(np.float32)
y = np.where(rng.random(pairs) < 0.4, 1 - truth, truth).astype(np.float32)  # eps = 0.4
data = PreferenceDataset(39, 4, 50, pairs)
data.add(obs, act, y, truth)
rc = RewardConfig(epochs=epochs, early_stop_acc=1.0, bf16=bf16, **extra)
tr = RewardTrainer(RewardEnsemble(39, 4, 3, 256, 3, seed=0), rc, SelectionConfig(method="tri"), torch.device("cpu"))
tr.train_epoch(data, 0)  # warm-up: allocator, caches
t = time.perf_counter()
stats = tr.train_round(data)
print(json.dumps({"s": time.perf_counter() - t, "clean_ratio": stats.clean_ratio}))
"""

PROBE_UPDATE = r"""
import json, sys, time, numpy as np, torch
torch.set_num_threads(1)
from trend_core.config import load_config
from trend_core.demos import Demos
from trend_core.learner import TrendLearner
n, bf16 = int(sys.argv[1]), sys.argv[2] == "1"
import os
base = "configs/protocol-base.toml" if os.path.exists("configs/protocol-base.toml") else "configs/quickstart.toml"
cfg = load_config(base, environ={}, overrides={"train": {"device": "cpu"}, "sac": {"bf16": bf16}})
rng = np.random.default_rng(1)
demo = Demos("button-press-v3", [rng.standard_normal((501, 39)).astype(np.float32)],
             [rng.uniform(-1, 1, (500, 4)).astype(np.float32)], [np.zeros(500, np.float32)], [True], [0])
lrn = TrendLearner(cfg, 39, 4, demo, torch.device("cpu"))
size = 100_000
d = np.random.default_rng(0)
lrn.replay.add_batch(d.standard_normal((size, 39)).astype(np.float32), d.uniform(-1, 1, (size, 4)).astype(np.float32),
                     d.standard_normal((size, 39)).astype(np.float32), d.random(size).astype(np.float32),
                     np.zeros(size, bool))
lrn.env_steps, lrn.reward_rounds = 10_000, 1
for _ in range(30):
    lrn.update()
t = time.perf_counter()
for _ in range(n):
    lrn.update()
print(json.dumps({"s": (time.perf_counter() - t) / n}))
"""


def cpu_protocol_sets() -> list[str]:
    """The settings both trees can run: the CPU protocol as it was when the speed goal was set
    (cpu-e20; today's cpu protocol uses options the older commits do not have). Each tree reads its
    own base config (configs/protocol-base.toml, older trees' quickstart.toml), so settings it turns on
    (sac.compile) count for the new one."""
    from learn import PROTOCOLS

    return list(PROTOCOLS["cpu-e20"]["set"])


def worktree(commit: str) -> Path:
    """The older commit checked out beside this tree (made once, reused)."""
    sha = subprocess.check_output(["git", "rev-parse", "--short", commit], cwd=ROOT, text=True).strip()
    path = Path(tempfile.gettempdir()) / f"trend_base_{sha}"
    if not (path / "trend_core").is_dir():
        shutil.rmtree(path, ignore_errors=True)
        subprocess.run(["git", "worktree", "prune"], cwd=ROOT, check=True)
        subprocess.run(["git", "worktree", "add", "--detach", str(path), sha], cwd=ROOT, check=True,
                       stdout=subprocess.DEVNULL)
    return path


def _env(tree: Path) -> dict[str, str]:
    return dict(os.environ, PYTHONPATH=str(tree), MUJOCO_GL=os.environ.get("MUJOCO_GL", "egl"),
                OMP_NUM_THREADS="1", PYTHONUNBUFFERED="1")


def probe(tree: Path, code: str, *args: str) -> dict:
    out = subprocess.run([sys.executable, "-c", code, *args], cwd=tree, env=_env(tree), check=True,
                         capture_output=True, text=True)
    return json.loads(out.stdout.strip().splitlines()[-1])


def train_wall(tree: Path, steps: int, sets: list[str]) -> float:
    with tempfile.TemporaryDirectory() as d:
        base = "configs/protocol-base.toml" if (tree / "configs" / "protocol-base.toml").exists() else \
            "configs/quickstart.toml"  # older trees: their quickstart was the protocols' base
        cmd = [sys.executable, "-m", "services.cli", "train", "-c", base, "--run-dir",
               str(Path(d) / "run"), "--steps", str(steps), "--no-progress"]
        for s in sets:
            cmd += ["--set", s]
        t = time.perf_counter()
        subprocess.run(cmd, cwd=tree, env=_env(tree), check=True, stdout=subprocess.DEVNULL,
                       stderr=subprocess.DEVNULL)
        return time.perf_counter() - t


def alternate(repeats: int, measure) -> dict[str, list[float]]:
    """measure(side) for side in (old, new), the order flipping every repeat."""
    out: dict[str, list[float]] = {"old": [], "new": []}
    for r in range(repeats):
        for side in (("old", "new") if r % 2 == 0 else ("new", "old")):
            out[side].append(measure(side))
    return out


def summary(times: dict[str, list[float]]) -> dict[str, object]:
    ratios = [n / o for n, o in zip(times["new"], times["old"], strict=True)]
    return {"old_s": times["old"], "new_s": times["new"], "ratio": float(np.median(ratios)),
            "ratio_min": float(np.min(ratios)), "ratio_max": float(np.max(ratios))}


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__)
    p.add_argument("--base", required=True, help="the older commit to time against")
    p.add_argument("--quick", action="store_true", help="small sizes, one repeat each (under a minute)")
    p.add_argument("--repeats", type=int, default=3)
    p.add_argument("--labels", type=int, default=1200)
    p.add_argument("--epochs", type=int, default=10)
    p.add_argument("--updates", type=int, default=300)
    p.add_argument("--steps", type=int, default=15_000, help="env steps of the `trend train` stretch")
    p.add_argument("--only", nargs="*", default=["reward", "update", "train"])
    p.add_argument("--reward-option", action="append", default=[], metavar="KEY=VALUE",
                   help="a reward.* option (JSON value) for this tree's reward round only, e.g. "
                        "backprop_selected_only=true")
    p.add_argument("--precision", choices=["auto", "bf16", "fp32"], default="auto",
                   help="auto: bf16 where this CPU computes it in hardware, else fp32")
    args = p.parse_args()
    from trend_core.provenance import cpu_has_native_bf16

    bf16 = args.precision == "bf16" or (args.precision == "auto" and cpu_has_native_bf16())
    flag, prec = ("1" if bf16 else "0"), ("bf16" if bf16 else "fp32")
    if args.quick:
        args.repeats, args.labels, args.epochs, args.updates, args.steps = 2, 256, 2, 60, 0
    trees = {"old": worktree(args.base), "new": ROOT}
    out: dict[str, object] = {"bench": "vs_commit", "base": args.base, "head": subprocess.check_output(
        ["git", "rev-parse", "--short", "HEAD"], cwd=ROOT, text=True).strip(), "repeats": args.repeats}
    if "reward" in args.only:
        extra = {k: json.loads(v) for k, v in (o.split("=", 1) for o in args.reward_option)}
        res = alternate(args.repeats, lambda s: probe(trees[s], PROBE_REWARD, str(args.labels), str(args.epochs),
                                                      flag, json.dumps(extra if s == "new" else {}))["s"])
        out["reward_round"] = {"labels": args.labels, "epochs": args.epochs, "bf16": bf16,
                               "new_reward_options": extra, **summary(res)}
        print(f"reward round ({args.labels} labels, {args.epochs} epochs): old {np.median(res['old']):.1f}s new "
              f"{np.median(res['new']):.1f}s -> {out['reward_round']['ratio']:.2f}x the time")
    if "update" in args.only:
        res = alternate(args.repeats, lambda s: probe(trees[s], PROBE_UPDATE, str(args.updates), flag)["s"])
        out["update"] = {"updates": args.updates, "bf16": bf16, **summary(res)}
        print(f"update (batch 256, {prec}): old {1e3 * np.median(res['old']):.1f} ms new "
              f"{1e3 * np.median(res['new']):.1f} ms -> {out['update']['ratio']:.2f}x the time")
    if "train" in args.only and args.steps > 0:
        sets = cpu_protocol_sets() + [f"train.total_steps={args.steps}", f"sac.bf16={str(bf16).lower()}",
                                      f"reward.bf16={str(bf16).lower()}"]
        res = alternate(args.repeats, lambda s: train_wall(trees[s], args.steps, sets))
        out["train"] = {"steps": args.steps, "set": sets, **summary(res)}
        print(f"trend train ({args.steps} env steps, CPU protocol): old {np.median(res['old']):.0f}s new "
              f"{np.median(res['new']):.0f}s -> {out['train']['ratio']:.2f}x the time")
    emit(out)


if __name__ == "__main__":
    main()
