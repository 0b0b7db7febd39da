"""Learning benchmark: a grid of method x task x eps x seed on `trend train`, a JSON report built
from the run folders, the README's table, and the paper's figures (success vs env steps, mean +- std
over seeds; clean-label ratio).

Methods (the paper's Figures 2, 3 and 5):
  trend         tri-teaching + demos + BC regulariser (TREND)
  pebble        no selection + demos + BC regulariser (PEBBLE+demo)
  rime          RIME's selector + demos + BC regulariser (RIME+demo)
  self          self-teaching + demos + BC regulariser (ablation)
  trend-nodemo  tri-teaching, no demos, no BC
  bc            BC pretraining on the demos only, no online RL
  oracle        SAC + BC on the simulator's true reward, no labels (the ceiling for any labeller)

    python bench/learn.py --quick                                   # < 1 minute, smoke-sized
    python bench/learn.py --protocol cpu                            # the CPU protocol (README)
    python bench/learn.py --protocol cpu --report-only              # rebuild JSON/table/plot from finished runs
    python bench/learn.py --protocol cpu-anchor-r4 --out bench/results/runs/learn_cpu-anchor-r4 --report-only \
        --with-runs bench/results/runs/learn_cpu-anchor                 # ... with the oracle/BC runs it shares
    python bench/learn.py --protocol gpu                            # the paper's settings, for a GPU

Runs are resumable and never repeated: a run folder whose `bench_run.json` says it finished with the
same settings is read, not re-run, so a grid can be spread over several sessions (`--seeds` a few at a
time) and the report always covers every finished run in the output folder. The report
(`--json`, by default bench/results/learn_<protocol>.json) holds every run's figures and exact
config, the paired differences between methods over the seeds both have, and a "summary" block.
"""

from __future__ import annotations

import argparse
import itertools
import json
import re
import subprocess
import sys
import time
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import numpy as np
from _common import ROOT, emit

from trend_core.config import RENAMED, migrate_stored
from trend_core.tasks import PAPER_TASKS

METHODS: dict[str, list[str]] = {
    "trend": ["selection.method=tri", "bc.enabled=true"],
    "pebble": ["selection.method=none", "bc.enabled=true"],
    "rime": ["selection.method=rime", "bc.enabled=true"],
    "self": ["selection.method=self", "bc.enabled=true"],
    "trend-nodemo": ["selection.method=tri", "bc.enabled=false"],
    "bc": ["train.online=false"],
    "oracle": ["train.oracle_reward=true", "bc.enabled=true"],
}

# The 20k-step protocol of the earlier README table (kept so those figures stay reproducible).
CPU_20K = ["train.torch_threads=1", "train.eval_every=2500", "sac.seed_steps=5000",
           "query.interval_steps=2500", "query.per_round=200", "query.budget=1200",
           "sac.init_temperature=0.01", "reward.reinit_each_round=true", "selection.keep_rate_warmup_epochs=10"]

CALIB = [*CPU_20K, "train.eval_every=5000", "train.checkpoint_every=10000", "train.checkpoint_keep=10"]

CPU_PROTOCOL_UNCAPPED = [*CALIB, "query.interval_steps=2500", "query.per_round=100", "query.budget=4000",
                         "reward.epochs=10", "selection.keep_rate_warmup_epochs=5", "reward.reinit_each_round=false",
                         "sac.critic_layernorm=true", "bc.prior_weight=1", "bc.prior_weight_end=0.1",
                         "bc.prior_decay_steps=30000", "bc.q_normalize=true", "bc.q_scale=std"]
FP32 = ["sac.bf16=false", "reward.bf16=false"]
# Carried rounds train at most 5,000 pair visits a model (10 epochs up to 500 labels, then fewer, down
# to one pass over 3,800): 0.24x the reward training of 10 epochs over every label every round.
CPU_PROTOCOL = [*CPU_PROTOCOL_UNCAPPED, "reward.max_round_pairs=5000"]
MOVING_ANCHOR = ["sac.actor_avg_tau=0.0001", "bc.prior_anchor=averaged"]
# cpu-anchor-r4: the moving anchor with fresh reward models every 4th round; the base of its variants
ANCHOR_R4 = [*CPU_PROTOCOL, *FP32, *MOVING_ANCHOR, "reward.reinit_every=4"]


def cpu_grid(sets: list[str]) -> dict:
    """A 100k-step CPU protocol's grid: Button-Press, eps 0.4, five seeds of every method, two runs
    at a time, each final policy (and checkpoint) re-evaluated on 100 episodes; only the settings vary."""
    return {"config": "configs/protocol-base.toml", "tasks": ["button-press-v3"], "eps": [0.4],
            "seeds": [0, 1, 2, 3, 4], "methods": ["trend", "pebble", "oracle", "bc", "rime"],
            "steps": 100_000, "parallel": 2, "final_episodes": 100, "set": sets}


PROTOCOLS = {
    # 2-core CPU, the earlier protocol: Button-Press, eps 0.4, 1 demo, 20k env steps. The first 5k act
    # with the BC policy, then 200 queries every 2.5k steps (1,200 labels). SAC's initial temperature
    # 0.01 instead of PEBBLE's 0.1; fresh reward models every round with co-teaching's keep-rate
    # warm-up. Batch 256 with bf16 autocast (configs/protocol-base.toml); two runs at a time, one thread each.
    "cpu-20k": {"config": "configs/protocol-base.toml", "tasks": ["button-press-v3"], "eps": [0.4], "seeds": [0, 1, 2],
                "methods": ["trend", "pebble", "bc"], "steps": 20_000, "parallel": 2, "final_episodes": 100,
                "set": CPU_20K},
    # Calibrating the budget: SAC + BC on the true reward with cpu-20k's SAC/BC settings, 100k steps,
    # every 10k-step checkpoint kept and re-evaluated on 100 episodes (oracle_budget in the report).
    "oracle-calib": {"config": "configs/protocol-base.toml", "tasks": ["button-press-v3"], "eps": [0.4],
                     "seeds": [0, 1, 2, 3, 4], "methods": ["oracle"], "steps": 100_000, "parallel": 2,
                     "final_episodes": 100, "set": CALIB},
    # The oracle-calibrated CPU protocol (README): 100k env steps; the first 5k act with the BC
    # policy, then 100 queries every 2.5k steps (3,900 labels in 39 rounds; PEBBLE/RIME's Meta-World
    # budgets are 10k-20k) into reward models carried across rounds, 10 epochs a round, the keep-rate
    # warm-up over the run's first 5 epochs. Beyond the paper, for every method alike (each measured,
    # README): LayerNorm critics (RLPD); a frozen copy of the BC policy as a prior whose weight falls
    # from 1 to a floor of 0.1 over the first 30k steps; TD3+BC's scale-free Q term, divided by Q's
    # spread over the batch (bc.q_scale=std: a Bradley-Terry reward's free offset moves mean |Q|, not
    # its spread). Q-filtered BC failed here: after BC pretraining the policy's mean action sits at the
    # critic's local maximum, so the filter dropped every demo row and success fell to 0%.
    # In fp32: bf16 autocast paid only on CPUs with bf16 units (AMX), and ran 6x slower than fp32 on
    # one without them, so a protocol in bf16 could only be run on some machines. Carried reward
    # rounds capped at 5,000 pair visits (reward.max_round_pairs): on seed 0 the same clean ratio and
    # r_hat-true correlation as 10 epochs over every label, in 53 min instead of ~95.
    "cpu": cpu_grid([*CPU_PROTOCOL, *FP32]),
    # The same with the prior's anchor moving (2026-12-21): a Polyak average of the actor's weights
    # (sac.actor_avg_tau = 1e-4, ~10k updates) is the evaluated and deployed policy, and the prior's
    # 0.1 floor pulls towards it instead of the frozen BC policy, so the floor limits how fast the
    # policy moves, not where it may go. The frozen anchor held the oracle at ~81%; this one let it
    # end at 100% on seeds 0 and 1 (README, "A moving anchor and an averaged actor").
    "cpu-anchor": cpu_grid([*CPU_PROTOCOL, *FP32, *MOVING_ANCHOR]),
    # The same with fresh reward models every 4th round (reward.reinit_every = 4, 2026-12-21), for
    # every method alike: with the moving anchor the carried models of cpu-anchor lagged the policy
    # (TREND seed 0 ended below its BC policy); fresh ones trained on every label so far follow it
    # (README, "Fresh reward models every fourth round"). The oracle and BC never train r_hat, so
    # their runs are cpu-anchor's, bit for bit.
    "cpu-anchor-r4": cpu_grid(ANCHOR_R4),
    # The same with a pessimistic reward (2026-12-22, sac.reward_pessimism = 1): SAC trains on the reward
    # models' mean minus one spread of the members, each standardised over the replay buffer first, so
    # the policy is not led where r_hat's models disagree. Its seed-1 screen ended at 89% where the
    # protocol's own seed 1 collapsed to 13% on the same CPU (README, "Two policy-side levers").
    # The oracle and BC never use r_hat, so their runs are cpu-anchor's.
    "cpu-anchor-r4-pess": cpu_grid([*ANCHOR_R4, "sac.reward_pessimism=1.0"]),
    # The same with a small constant pull towards the frozen BC policy beside the moving anchor's
    # (2026-12-22, bc.frozen_prior_weight = 0.02), so nothing leads the policy far below the policy it
    # started from. Its seed-1 screen ended at 73% where the protocol's own seed 1 collapsed to 13% on
    # the same CPU. Unlike the pessimism, it acts on the oracle too (its BC prior), so the oracle is
    # this protocol's own; BC never trains SAC, so its runs are cpu-anchor's.
    "cpu-anchor-r4-fp": cpu_grid([*ANCHOR_R4, "bc.frozen_prior_weight=0.02"]),
    # The same with free demo-vs-agent preference pairs (2026-12-22, reward.demo_pairs = 100 a round,
    # as many as the labeller's): the demo window at the agent segment's episode step, the demo
    # preferred, trusted outside the selector (Ibarz et al. 2018). At 20k steps of a cpu-anchor-r4-fp run
    # 95% of such pairs agreed with the true returns, against the teacher's 60%. Every method with demos
    # gets them alike; the oracle and BC never train r_hat, so theirs are cpu-anchor-r4-fp's and cpu-anchor's.
    "cpu-anchor-r4-fp-dp": cpu_grid([*ANCHOR_R4, "bc.frozen_prior_weight=0.02", "reward.demo_pairs=100"]),
    # Its pairs tapered (2026-12-23): 100 a round at the start, linearly fewer to none at 100k. In its
    # seed 3/4 screen the new pairs' agreement with the true returns fell to 0.61-0.69 by 100k as the
    # policy learned, and r_hat's pool ranking fell with it on seed 4 (0.91 at 40k, 0.81 at 100k).
    "cpu-anchor-r4-fp-dpt": cpu_grid([*ANCHOR_R4, "bc.frozen_prior_weight=0.02", "reward.demo_pairs=100",
                                      "reward.demo_pairs_end=0", "reward.demo_pairs_decay_steps=100000"]),
    # The frozen pull's protocol acting with pink noise (2026-12-23, sac.noise_beta = 1, Eberhard et al.
    # 2023), every method alike. On its weak seeds the policy presses the buttons left of centre (where
    # the one demo's is) and misses those right of it: at 100k, 20 episodes each, success 100% for
    # button x < 0 against 0% (seed 0 of -dp) and 20% (seed 3 of -fp) for x > 0, and in seed 0's last
    # 100 replay episodes none with the button at x > 0.03 brought the hand within 2 cm of its x.
    # White noise at sigma ~0.1 averages out within a few steps; pink noise's sum over 100 steps
    # spreads ~5x as far (tests/test_exploration.py), so the hand's path drifts with it.
    "cpu-anchor-r4-fp-pink": cpu_grid([*ANCHOR_R4, "bc.frozen_prior_weight=0.02", "sac.noise_beta=1"]),
    # Pink noise with the pessimistic reward (2026-12-23): on seed 4 of -pink the noise took the policy
    # to states no label covered (the hand far right and up), r_hat rated them above the expert's
    # successes and success fell from 85% at 40k to 43%; mean minus spread of the standardised members
    # is lowest exactly where they disagree, off the labelled states.
    "cpu-anchor-r4-fp-pink-pess": cpu_grid([*ANCHOR_R4, "bc.frozen_prior_weight=0.02", "sac.noise_beta=1",
                                            "sac.reward_pessimism=1.0"]),
    # -pink-pess with uniform queries instead of disagreement sampling (2026-12-24/25): tri-teaching's
    # models each train on a different subset and disagree most around the labels one peer dropped, so
    # disagreement sampling may ask where a peer's selection differs rather than where r_hat is unsure.
    # TREND 97 / 58 / 55 / 86 / 97% on seeds 0-4 against 81 / 75 / 93 / 73 / 68% (paired +1 +- 12),
    # PEBBLE+demo 100 / 39% on seeds 1, 4 against 17 / 47%: not a lever for TREND's margin.
    # The oracle and BC never query, so their runs are -pink-pess's and cpu-anchor's.
    "cpu-anchor-r4-fp-pink-pess-unif": cpu_grid([*ANCHOR_R4, "bc.frozen_prior_weight=0.02", "sac.noise_beta=1",
                                                 "sac.reward_pessimism=1.0", "query.sampling=uniform"]),
    # -pink-pess with a reward of the state alone (2026-12-25, reward.use_action = false), every method
    # alike: Meta-World's reward reads only the state, so a learned r_hat(s, a)'s dependence on the
    # action is fitted from correlation, and the actor climbs dr_hat/da directly (it is part of dQ/da).
    # The oracle and BC never use r_hat, so their runs are -pink-pess's and cpu-anchor's.
    "cpu-anchor-r4-fp-pink-pess-state": cpu_grid([*ANCHOR_R4, "bc.frozen_prior_weight=0.02", "sac.noise_beta=1",
                                                  "sac.reward_pessimism=1.0", "reward.use_action=false"]),
    # The demo pairs with pink noise and the pessimistic reward (2026-12-23): -dp's weakest seed (0,
    # 57%) never reached the buttons right of centre, which pink noise did on its 20k checkpoint
    # (probe: 0% -> 19%), and -pink-pess held seed 4 (68% against -pink's 43%) but not -dp's 73%.
    "cpu-anchor-r4-fp-dp-pink-pess": cpu_grid([*ANCHOR_R4, "bc.frozen_prior_weight=0.02", "reward.demo_pairs=100",
                                               "sac.noise_beta=1", "sac.reward_pessimism=1.0"]),
    # The same with twice the labels (2026-12-22): 200 queries every 2.5k steps, 7,600 in 38 rounds. At
    # eps 0.4 a label carries (1 - 2 eps)^2 = 4% of a clean label's information, so cpu-anchor-r4's 3,800
    # are worth ~150 clean ones; the paper's 20,000 would make fresh rounds cost more than the run's SAC.
    "cpu-anchor-r4-q200": cpu_grid([*ANCHOR_R4, "query.per_round=200", "query.budget=8000"]),
    # Its first runs: bf16 autocast (protocol-base.toml's setting) on a CPU with AMX, 10 epochs over
    # every label every round (bench/results/learn_cpu-bf16.json).
    "cpu-bf16": cpu_grid(CPU_PROTOCOL_UNCAPPED),
    # fp32, 10 epochs over every label every round: the screen of reward.max_round_pairs' baseline.
    "cpu-uncapped": {"config": "configs/protocol-base.toml", "tasks": ["button-press-v3"], "eps": [0.4],
                     "seeds": [0], "methods": ["trend"], "steps": 100_000, "parallel": 2, "final_episodes": 100,
                     "set": [*CPU_PROTOCOL_UNCAPPED, *FP32]},
    # The protocol before it (20 epochs, 400 queries every 10k, fresh models, the paper's BC term).
    "cpu-e20": {"config": "configs/protocol-base.toml", "tasks": ["button-press-v3"], "eps": [0.4],
                "seeds": [0, 1, 2, 3, 4], "methods": ["trend", "pebble", "oracle", "bc"], "steps": 100_000,
                "parallel": 2, "final_episodes": 100,
                "set": [*CALIB, "query.interval_steps=10000", "query.per_round=400", "query.budget=4000",
                        "reward.epochs=20", "selection.keep_rate_warmup_epochs=5"]},
    # The paper's settings as far as it states them (PEBBLE's otherwise): 1M steps, batch 512, fp32,
    # 100 queries every 5k steps; all three tasks and noise levels, five seeds.
    "gpu": {"config": "configs/button-press.toml", "tasks": list(PAPER_TASKS),
            "eps": [0.2, 0.3, 0.4], "seeds": [0, 1, 2, 3, 4], "methods": list(METHODS), "steps": 1_000_000,
            "parallel": 4, "final_episodes": 100, "set": ["train.device=cuda"]},
    "quick": {"config": "configs/protocol-base.toml", "tasks": ["button-press-v3"], "eps": [0.4], "seeds": [0],
              "methods": ["trend", "pebble", "bc"], "steps": 1000, "parallel": 2, "final_episodes": 3,
              "set": ["train.torch_threads=1", "env.episode_length=250", "train.eval_every=500",
                      "train.eval_episodes=2", "sac.seed_steps=250", "query.interval_steps=250",
                      "query.per_round=20",
                      "bc.pretrain_steps=200", "sac.batch_size=64"]},
}

RUN_RECORD = "bench_run.json"  # in each run folder: how it was run, how long it took, its re-evaluation


def run_name(method: str, task: str, eps: float, seed: int) -> str:
    return f"{method}_{task}_eps{eps:g}_s{seed}"


def run_one(out: Path, config: str, method: str, task: str, eps: float, seed: int, steps: int,
            extra: list[str], final_episodes: int = 0, checkpoint_curve: bool = False) -> dict:
    """Train one run (or read it back if it already finished with the same settings) and re-evaluate
    its final policy on ``final_episodes`` fresh episodes (and, with ``checkpoint_curve``, every
    checkpoint it kept)."""
    run_dir = out / run_name(method, task, eps, seed)
    sets = run_sets(method, task, eps, seed, extra)
    args = [sys.executable, "-m", "services.cli", "train", "-c", str(ROOT / config), "--run-dir", str(run_dir),
            "--steps", str(steps), "--no-progress"]
    for s in sets:
        args += ["--set", s]
    record_path = run_dir / RUN_RECORD
    done = json.loads(record_path.read_text()) if record_path.exists() else None
    want = resolved_config(ROOT / config, sets, steps)
    same = done is not None and recorded_config(done) == want
    if not same or done.get("rc") != 0:
        t0 = time.time()
        run_dir.mkdir(parents=True, exist_ok=True)
        with open(out / f"{run_dir.name}.log", "ab") as log:
            rc = subprocess.run(args, cwd=ROOT, stdout=log, stderr=subprocess.STDOUT).returncode
        done = {"rc": rc, "args": args[3:], "wall_s": time.time() - t0 + earlier_parts_s(_metrics(run_dir)),
                "command": " ".join(args[3:]), "config": want}
        record_path.write_text(json.dumps(done, indent=1))
    # A re-evaluation that failed (trend eval's error is in the log) is not recorded, so running the
    # same command again retries it instead of reporting the run without its figure.
    if done["rc"] == 0 and final_episodes and (done.get("final_episodes") != final_episodes
                                               or done.get("final_reeval") is None):
        reeval = final_reeval(run_dir, final_episodes)
        if reeval is not None:
            done["final_reeval"], done["final_episodes"] = reeval, final_episodes
            record_path.write_text(json.dumps(done, indent=1))
    if done["rc"] == 0 and checkpoint_curve and final_episodes and not done.get("reeval_curve"):
        curve = checkpoint_reevals(run_dir, final_episodes)
        if curve:
            done["reeval_curve"] = curve
            record_path.write_text(json.dumps(done, indent=1))
    averaged = (done.get("config") or {}).get("sac", {}).get("actor_avg_tau", 0) > 0
    if done["rc"] == 0 and checkpoint_curve and final_episodes and averaged and not done.get("reeval_curve_online"):
        # The run evaluates its averaged actor; the online one's curve beside it says what averaging did.
        curve = checkpoint_reevals(run_dir, final_episodes, online=True)
        if curve:
            done["reeval_curve_online"] = curve
            record_path.write_text(json.dumps(done, indent=1))
    return {"method": method, "task": task, "eps": eps, "seed": seed, "run_dir": str(run_dir), **done}


def run_sets(method: str, task: str, eps: float, seed: int, extra: list[str]) -> list[str]:
    """The --set items of one run of the grid: its cell, the protocol's settings, then the method's."""
    return [f"run={method}", f"env.task={task}", f"teacher.eps={eps}", f"train.seed={seed}", *extra,
            *METHODS[method], *method_extras(method, extra)]


def resolved_config(config: Path, sets: list[str], steps: int) -> dict:
    """The config a run gets from these settings (what decides whether a finished run can be reused:
    the same config however the --set items were ordered or spelled)."""
    from services.config import load_service_config
    from trend_core.config import parse_overrides

    cfg = load_service_config(config, environ={}, overrides=parse_overrides(sets))
    cfg.train.total_steps = steps
    return cfg.model_dump(mode="json")


def as_today(stored: dict) -> dict | None:
    """A finished run's recorded config as today's code resolves it: renamed keys moved, keys added
    since filled with their defaults (every option added later is off by default, so an older run ran
    with exactly that). None if it no longer validates (a setting was removed)."""
    from pydantic import ValidationError

    from services.config import ServiceConfig

    try:
        return ServiceConfig.model_validate(migrate_stored(stored)).model_dump(mode="json")
    except ValidationError:
        return None


def recorded_config(done: dict) -> dict | None:
    """The config a finished run's record says it ran with, as today's code resolves it. Records
    older than the "config" field hold the command's arguments: their --set items are resolved again
    (under today's key names) against the config file they name."""
    if "config" in done:
        return as_today(done["config"])
    args = done.get("args") or []
    try:
        config = ROOT / "configs" / Path(args[args.index("-c") + 1]).name  # today's copy of the file
        if config.name == "quickstart.toml":  # the protocols ran on it before it followed the protocol:
            config = config.with_name("protocol-base.toml")  # its frozen copy
        steps = int(args[args.index("--steps") + 1])
    except (ValueError, IndexError):
        return None
    sets = [args[i + 1] for i, a in enumerate(args[:-1]) if a == "--set"]
    sets = [f"{RENAMED.get(k, k)}={v}" for k, _, v in (item.partition("=") for item in sets)]
    return resolved_config(config, sets, steps)


def method_extras(method: str, sets: list[str]) -> list[str]:
    """Settings a method's own paper prescribes that depend on the protocol: RIME ramps its reward
    learning rate over the first third of the feedback budget and stops early on its own targets."""
    if method != "rime":
        return []
    budgets = [int(s.split("=", 1)[1]) for s in sets if s.startswith("query.budget=")]
    budget = budgets[-1] if budgets else 20_000
    return [f"reward.lr_warmup_labels={max(1, budget // 3)}", "reward.early_stop_on=selected"]


def _trend_eval(ckpts: list[Path], episodes: int, online: bool = False) -> list[dict]:
    res = subprocess.run([sys.executable, "-m", "services.cli", "eval", *map(str, ckpts), "--episodes", str(episodes),
                          "--threads", "1", *(["--online-actor"] if online else [])],
                         cwd=ROOT, capture_output=True, text=True)
    if res.returncode != 0:
        print(f"trend eval failed on {ckpts}: {res.stderr.strip()[-500:]}", file=sys.stderr)
        return []
    return [json.loads(line) for line in res.stdout.strip().splitlines()]


def final_reeval(run_dir: Path, episodes: int) -> float | None:
    """The final policy's success on ``episodes`` fresh episodes (`trend eval`): the run's own last
    evaluation has only ``train.eval_episodes`` (10 on the CPU protocol, a standard error of ~15 points)."""
    from trend_core.runfolder import RunFolder

    ckpt = RunFolder(run_dir).latest_checkpoint()
    out = _trend_eval([ckpt], episodes) if ckpt is not None else []
    return float(out[-1]["success_rate"]) if out else None


def checkpoint_reevals(run_dir: Path, episodes: int, online: bool = False) -> list[list[float]]:
    """[env steps, success] of every kept checkpoint on ``episodes`` fresh episodes: what the same run
    would have ended at with a smaller budget (the runs are deterministic, so a shorter run is the
    prefix of a longer one) - the oracle's calibration curve. ``online``: the online actor's, where
    the run evaluates an averaged one."""
    ckpts = sorted((run_dir / "checkpoints").glob("ckpt_*.pt"))
    return [[int(r["env_steps"]), float(r["success_rate"])] for r in _trend_eval(ckpts, episodes, online)]


def _mean(values) -> float | None:
    """Mean over the runs that have the figure (None where none has it)."""
    xs = [v for v in values if v is not None]
    return float(np.mean(xs)) if xs else None


def time_split(metrics: list[dict]) -> dict[str, float] | None:
    """Seconds of training in each phase of `trend train`'s loop (its ``timing`` rows summed: BC
    pretraining, SAC updates, reward rounds, evaluations, checkpoints, the rest; ``wall``, their sum),
    or None for a run from before the loop kept them."""
    rows = [r for r in metrics if r.get("kind") == "timing"]
    if not rows:
        return None
    keys = [k for k in rows[0] if k.endswith("_s")]
    return {k[:-2]: float(sum(r.get(k, 0.0) for r in rows)) for k in keys}


def time_fractions(split: dict[str, float] | None) -> dict[str, float] | None:
    """Each phase's share of the training wall time."""
    if not split or not split.get("wall"):
        return None
    return {k: v / split["wall"] for k, v in split.items() if k != "wall"}


def _mean_fractions(fracs: list[dict[str, float] | None]) -> dict[str, float] | None:
    """Phase by phase, the mean share over the runs that kept timing rows."""
    have = [f for f in fracs if f]
    return {k: float(np.mean([f[k] for f in have])) for k in have[0]} if have else None


def summarise(run: dict, budgets: list[int]) -> dict:
    """One run's figures, from its run folder."""
    from services.plot import load_run

    data = load_run(Path(run["run_dir"]))
    ev = data["eval"]
    steps = np.array([s for s, _ in ev], float)
    succ = np.array([v for _, v in ev], float)
    at = {str(b): float(succ[steps <= b][-1]) if (steps <= b).any() else None for b in budgets}
    if len(steps) > 1:
        auc = float(np.trapezoid(succ, steps) / (steps[-1] - steps[0]))
    else:
        # One evaluation (BC alone: the policy never changes) is no curve; its level is the
        # re-evaluated success where there is one, not the in-run figure from a few episodes.
        auc = run.get("final_reeval", float(succ[0]) if len(succ) else None)
    clean = [c for _, c in data["clean"]]
    clean_le = [c for _, c in data["clean_last_epoch"]]
    metrics = _metrics(Path(run["run_dir"]))
    rounds = [r for r in metrics if r.get("kind") == "reward"]
    trains = [r for r in metrics if r.get("kind") == "train"]
    return {**{k: v for k, v in run.items() if k != "args"},
            "final_success": float(succ[-1]) if len(succ) else None, "success_at": at, "auc": auc,
            "clean_ratio": _mean(clean), "clean_ratio_last": float(clean[-1]) if clean else None,
            # the same, counting only each round's last epoch (the selection after its warm-up)
            "clean_ratio_last_epoch": _mean(clean_le),
            "labels": int(rounds[-1]["labels_total"]) if rounds else 0,
            "env_steps": int(trains[-1]["env_steps"]) if trains else (int(steps[-1]) if len(steps) else 0),
            "reward_true_pair_acc_last": rounds[-1].get("reward_true_pair_acc") if rounds else None,
            # [env steps, labels trained on so far] after each reward round: labels by checkpoint
            "label_schedule": [[int(r["env_steps"]), int(r["labels_total"])] for r in rounds],
            "time_split_s": time_split(metrics),  # where the run's training time went, phase by phase
            "config": migrate_stored(data["config"]), "provenance": data["provenance"]}  # what it ran with


def _metrics(run_dir: Path) -> list[dict]:
    p = run_dir / "metrics.jsonl"
    return [json.loads(line) for line in p.read_text().splitlines()] if p.exists() else []


def earlier_parts_s(metrics: list[dict]) -> float:
    """Training time of the parts of a run before its last resume (0 for a run never resumed).
    A resumed run's record is written by the process that finished it; the parts before were
    killed, and its metrics keep each part's rows up to the checkpoint it resumed from, so each
    part's first-to-last row span is the time that part contributed (its startup aside)."""
    spans, first, last = 0.0, None, None
    for row in metrics:
        if row["kind"] == "resumed":
            if first is not None:
                spans += last - first
            first = last = None
            continue
        first = row["time"] if first is None else first
        last = row["time"]
    return spans  # only a part that a resume row closes counts: the last (finishing) part never does


def paired(rows: list[dict], a: str, b: str, key: str = "final_reeval") -> dict | None:
    """Method a minus method b over the seeds both have: mean, standard error, seeds."""
    va = {r["seed"]: r.get(key) for r in rows if r["method"] == a}
    vb = {r["seed"]: r.get(key) for r in rows if r["method"] == b}
    seeds = sorted(s for s in va if s in vb and va[s] is not None and vb[s] is not None)
    if not seeds:
        return None
    d = np.array([va[s] - vb[s] for s in seeds])
    se = float(d.std(ddof=1) / np.sqrt(len(d))) if len(d) > 1 else None
    return {"mean": float(d.mean()), "se": se, "seeds": seeds}


def build_report(rows: list[dict], protocol: str, proto: dict) -> dict:
    """Per method/eps aggregates, paired differences and the summary block for eps = 0.4."""
    table: dict[str, dict] = {}
    key = lambda r: (r["task"], r["eps"], r["method"])  # noqa: E731
    # seeds in order within a group: a --with-runs report gathers its runs folder by folder
    for (t, e, m), group in itertools.groupby(sorted(rows, key=lambda r: (*key(r), r["seed"])), key=key):
        g = list(group)
        fr = [r["final_reeval"] for r in g if r.get("final_reeval") is not None]
        fs = [r["final_success"] for r in g if r["final_success"] is not None]
        table.setdefault(t, {}).setdefault(f"{e:g}", {})[m] = {
            "seeds": [r["seed"] for r in g], "final_reeval": fr, "final_reeval_mean": _mean(fr),
            "final_reeval_std": float(np.std(fr)) if fr else None,
            "final_success": fs, "final_success_mean": _mean(fs),
            "auc_mean": _mean(r["auc"] for r in g),
            **{f"{k}_mean": _mean(r[k] for r in g)
               for k in ("clean_ratio", "clean_ratio_last", "clean_ratio_last_epoch", "reward_true_pair_acc_last")},
            "labels": _mean(r["labels"] for r in g), "env_steps": _mean(r["env_steps"] for r in g),
            "wall_s_mean": _mean(r.get("wall_s") for r in g),
            "time_fraction_mean": _mean_fractions([time_fractions(r.get("time_split_s")) for r in g]),
            "time_fraction_runs": sum(1 for r in g if r.get("time_split_s"))}
    comparisons = {}
    for t, e in {(r["task"], r["eps"]) for r in rows}:
        sub = [r for r in rows if r["task"] == t and r["eps"] == e]
        comparisons[f"{t}/eps{e:g}"] = {f"{a}_minus_{b}": paired(sub, a, b)
                                        for a, b in (("trend", "pebble"), ("trend", "bc"), ("trend", "oracle"),
                                                     ("pebble", "bc"), ("oracle", "bc"))}
    task0 = proto["tasks"][0]
    per_m = table.get(task0, {}).get("0.4", {})
    comp = comparisons.get(f"{task0}/eps0.4", {})
    success = {m: per_m.get(m, {}).get("final_reeval_mean") for m in ("oracle", "trend", "pebble", "bc", "rime")}
    oracle, trend = success["oracle"], success["trend"]
    summary = {"task": task0, "eps": 0.4, "success": success,
               "trend_minus_pebble": comp.get("trend_minus_pebble"), "trend_minus_bc": comp.get("trend_minus_bc"),
               "trend_over_oracle": trend / oracle if trend is not None and oracle else None,
               "clean_ratio_trend": per_m.get("trend", {}).get("clean_ratio_mean"),
               "steps": proto["steps"], "labels": per_m.get("trend", {}).get("labels"),
               "oracle_budget": oracle_budget(rows, task0),
               "label_efficiency": {m: eff for m in ("trend", "pebble", "rime", "self")
                                    if (eff := label_efficiency(rows, task0, m)) is not None}}
    return {"bench": "learn", "protocol": protocol, "final_episodes": proto["final_episodes"], "summary": summary,
            "table": table, "paired": comparisons, "runs": rows}


def labels_by(schedule: list[list[int]], steps: int) -> int:
    """Labels a run had trained on by ``steps`` env steps (its rounds' [env steps, labels] rows)."""
    return max([n for s, n in schedule if s <= steps], default=0)


def label_efficiency(rows: list[dict], task: str, method: str, eps: float = 0.4) -> dict | None:
    """What a method's labels bought over its seed's BC policy (the scripted labeller is free, so the
    budget is a choice; this is its price): success points over BC per 1,000 labels at the end
    (mean, SE, seeds), and per seed the labels trained on by the first re-evaluated checkpoint at
    least 20 points above BC (None: never reached; needs --checkpoint-curve)."""
    sel = [r for r in rows if r["task"] == task and r["eps"] == eps]
    bc = {r["seed"]: r.get("final_reeval") for r in sel if r["method"] == "bc"}
    runs = [r for r in sel if r["method"] == method and r.get("final_reeval") is not None
            and bc.get(r["seed"]) is not None and r.get("labels")]
    if not runs:
        return None
    per_k = np.array([100 * (r["final_reeval"] - bc[r["seed"]]) / (r["labels"] / 1000) for r in runs])
    to_gain = {}
    for r in runs:
        if r.get("reeval_curve") and r.get("label_schedule") is not None:
            hit = [s for s, v in sorted(r["reeval_curve"]) if v >= bc[r["seed"]] + 0.2 - 1e-9]
            to_gain[str(r["seed"])] = labels_by(r["label_schedule"], hit[0]) if hit else None
    se = float(per_k.std(ddof=1) / np.sqrt(len(per_k))) if len(per_k) > 1 else None
    return {"points_over_bc_per_1k_labels": {"mean": float(per_k.mean()), "se": se, "seeds": [r["seed"] for r in runs]},
            "labels_to_bc_plus_20": to_gain}


def oracle_budget(rows: list[dict], task: str, goal: float = 0.9) -> dict | None:
    """The smallest checkpoint budget at which the oracle's mean re-evaluated success reaches ``goal``."""
    curves = [dict(map(tuple, r["reeval_curve"])) for r in rows
              if r["method"] == "oracle" and r["task"] == task and r.get("reeval_curve")]
    if not curves:
        return None
    common = sorted(set.intersection(*[set(c) for c in curves]))
    mean = {s: float(np.mean([c[s] for c in curves])) for s in common}
    reached = [s for s in common if mean[s] >= goal]
    return {"goal": goal, "seeds": len(curves), "mean_by_steps": {str(s): mean[s] for s in common},
            "steps": reached[0] if reached else None}


def _pct(v: float | None, digits: int = 0) -> str:
    return "—" if v is None else f"{100 * v:.{digits}f}%"


def markdown_table(report: dict) -> str:
    """The README's learning table, generated from the report."""
    eps_n = report["final_episodes"]
    lines = [f"| method | ε | seeds | final success, re-evaluated on {eps_n} episodes (mean ± std) | per seed | AUC "
             "| clean labels (mean of rounds; last round) | labels | env steps | wall time per run |",
             "|---|---|---|---|---|---|---|---|---|---|"]
    names = {"trend": "**TREND**", "pebble": "PEBBLE + demo", "bc": "BC only (no online RL)", "rime": "RIME + demo",
             "oracle": "oracle: SAC + BC on the true reward", "self": "self-teaching + demo",
             "trend-nodemo": "TREND without demos"}
    for per_eps in report["table"].values():
        for e, per_m in sorted(per_eps.items(), reverse=True):
            for m in sorted(per_m, key=lambda x: list(names).index(x) if x in names else 99):
                v = per_m[m]
                per_seed = " / ".join(f"{100 * x:.0f}" for x in v["final_reeval"])
                spread = f"{_pct(v['final_reeval_mean'])} ± {_pct(v['final_reeval_std'])[:-1]}" \
                    if v["final_reeval_mean"] is not None else "—"
                clean = "—" if v["clean_ratio_mean"] is None else \
                    f"{_pct(v['clean_ratio_mean'])}; {_pct(v['clean_ratio_last_mean'])}"
                wall = "—" if v["wall_s_mean"] is None else f"{v['wall_s_mean'] / 60:.0f} min"
                share = v.get("time_fraction_mean")
                if share and v["wall_s_mean"] is not None:  # runs that kept timing rows: where the time went
                    timed = v.get("time_fraction_runs", len(v["seeds"]))
                    subset = "" if timed == len(v["seeds"]) else f"; {timed} of {len(v['seeds'])} runs timed"
                    wall += f" ({_pct(share['reward'])} reward rounds, {_pct(share['update'])} SAC updates{subset})"
                lines.append(f"| {names.get(m, m)} | {e} | {len(v['seeds'])} | {spread} | {per_seed}% | "
                             f"{_pct(v['auc_mean'])} | {clean} | {v['labels']:.0f} | {v['env_steps']:.0f} | {wall} |")
    eff = report["summary"].get("label_efficiency") or {}
    if eff:
        lines.append("")
        lines.append("Label efficiency (`summary.label_efficiency`): " + "; ".join(
            _efficiency_line(names.get(m, m), v) for m, v in eff.items()) + ".")
    return "\n".join(lines)


def _efficiency_line(name: str, v: dict) -> str:
    k = v["points_over_bc_per_1k_labels"]
    se = "" if k["se"] is None else f" ± {k['se']:.1f}"
    seeds = len(k["seeds"])
    text = f"{name} {k['mean']:+.1f}{se} points over BC per 1,000 labels ({seeds} seed{'s' if seeds > 1 else ''})"
    to = v["labels_to_bc_plus_20"]
    if to:
        text += ", labels by its first checkpoint 20 points above BC: " + " / ".join(
            "never" if n is None else f"{n:,}" for n in to.values()) + f" (seeds {', '.join(to)})"
    return text


def readme_marks(protocol: str) -> tuple[str, str]:
    """The README block a protocol's table goes into (the cpu protocol's is the plain one)."""
    tag = "learn-table" if protocol == "cpu" else f"learn-table:{protocol}"
    return f"<!-- {tag}:start -->", f"<!-- {tag}:end -->"


def write_readme_table(readme: Path, table: str, protocol: str = "cpu") -> None:
    """Replace the protocol's marked block in the README with the generated table."""
    start, end = readme_marks(protocol)
    text = readme.read_text()
    pat = re.compile(re.escape(start) + ".*?" + re.escape(end), re.S)
    if not pat.search(text):
        raise SystemExit(f"{readme} has no {start} ... {end} block")
    readme.write_text(pat.sub(lambda _m: f"{start}\n{table}\n{end}", text))


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--protocol", choices=list(PROTOCOLS), default="cpu")
    p.add_argument("--quick", action="store_true", help="the 'quick' protocol (a smoke-sized grid)")
    p.add_argument("--methods", nargs="+", choices=list(METHODS))
    p.add_argument("--seeds", nargs="+", type=int)
    p.add_argument("--eps", nargs="+", type=float)
    p.add_argument("--steps", type=int)
    p.add_argument("--parallel", type=int)
    p.add_argument("--out", default=None, help="run folders go here (default runs/learn_<protocol>)")
    p.add_argument("--json", default=None, help="the report (default bench/results/learn_<protocol>.json; "
                                                 "quick: <out>/learn.json)")
    p.add_argument("--final-episodes", type=int,
                   help="re-evaluate each run's final policy on this many fresh episodes (0: off)")
    p.add_argument("--checkpoint-curve", action="store_true",
                   help="also re-evaluate every kept checkpoint (the oracle's budget calibration)")
    p.add_argument("--report-only", action="store_true", help="run nothing: report the finished runs in --out")
    p.add_argument("--with-runs", action="append", default=[], type=Path, metavar="DIR",
                   help="with --report-only: also report the finished runs in DIR that --out lacks (e.g. "
                        "the oracle and BC runs another protocol shares, kept once)")
    p.add_argument("--with-methods", nargs="+", choices=list(METHODS), default=None, metavar="METHOD",
                   help="the methods a --with-runs folder may fill in (default: every method); e.g. "
                        "oracle bc, where that folder also holds another protocol's TREND runs")
    p.add_argument("--readme", default=None, help="write the generated table into this README's marked block")
    p.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                   help="extra config override for every run (after the protocol's own)")
    args = p.parse_args()
    protocol = "quick" if args.quick else args.protocol
    proto = dict(PROTOCOLS[protocol])
    for k in ("methods", "seeds", "eps", "steps", "parallel", "final_episodes"):
        if getattr(args, k) is not None:
            proto[k] = getattr(args, k)
    if args.with_runs and not args.report_only:
        p.error("--with-runs goes with --report-only")
    if args.with_methods and not args.with_runs:
        p.error("--with-methods goes with --with-runs")
    if proto["final_episodes"] < 0:
        p.error(f"--final-episodes must be 0 or more (got {proto['final_episodes']})")
    proto["set"] = [*proto["set"], *args.set]
    out = Path(args.out or ROOT / "runs" / f"learn_{protocol}")
    out.mkdir(parents=True, exist_ok=True)
    t0 = time.time()
    if args.report_only:  # every finished run in the folder, whatever grid it came from
        # --out's runs first: a --with-runs folder only fills in the (method, task, eps, seed) it lacks
        kept: dict[tuple, dict] = {}
        borrowed = set(args.with_methods or METHODS)
        for d in (out, *args.with_runs):
            for rec in sorted(d.glob(f"*/{RUN_RECORD}")):
                m = re.fullmatch(r"(.+)_(.+-v\d)_eps([\d.]+)_s(\d+)", rec.parent.name)
                if not m or m.group(1) not in (METHODS if d == out else borrowed):
                    continue
                key = (m.group(1), m.group(2), float(m.group(3)), int(m.group(4)))
                if key not in kept:
                    kept[key] = {"method": key[0], "task": key[1], "eps": key[2], "seed": key[3],
                                 "run_dir": str(rec.parent), **json.loads(rec.read_text())}
        runs = list(kept.values())
    else:
        grid = list(itertools.product(proto["methods"], proto["tasks"], proto["eps"], proto["seeds"]))
        with ThreadPoolExecutor(proto["parallel"]) as pool:
            runs = list(pool.map(lambda g: run_one(out, proto["config"], *g, proto["steps"], proto["set"],
                                                   proto["final_episodes"],
                                                   args.checkpoint_curve or g[0] == "oracle"), grid))
    failed = [r for r in runs if r["rc"] != 0]
    if failed:
        print(f"{len(failed)} runs failed: see {out}/*.log", file=sys.stderr)
    budgets = [proto["steps"] // 4, proto["steps"] // 2, proto["steps"]]
    rows = [summarise(r, budgets) for r in runs if r["rc"] == 0]
    report = build_report(rows, protocol, proto)
    table = markdown_table(report)
    print(table)
    json_path = Path(args.json) if args.json else (out / "learn.json" if protocol == "quick" else
                                                    ROOT / "bench" / "results" / f"learn_{protocol}.json")
    json_path.parent.mkdir(parents=True, exist_ok=True)
    json_path.write_text(json.dumps(report, indent=1))
    if args.readme:
        write_readme_table(Path(args.readme), table, protocol)
    from services.plot import plot_runs

    for t in proto["tasks"]:
        for e in proto["eps"]:
            dirs = [Path(r["run_dir"]) for r in rows if r["task"] == t and r["eps"] == e]
            if dirs:
                plot_runs(dirs, json_path.with_name(f"{json_path.stem}_{t}_eps{e:g}.png"), group_by="run")
    emit({"bench": "learn", "protocol": protocol, "steps": proto["steps"], "wall_s": time.time() - t0,
          "failed_runs": len(failed), "json": str(json_path), "summary": report["summary"],
          "ratio_trend_vs_pebble_reeval": ratio(report["summary"]["success"], "trend", "pebble"),
          "ratio_trend_vs_bc_reeval": ratio(report["summary"]["success"], "trend", "bc")})


def ratio(success: dict, a: str, b: str) -> float | None:
    """The ratio against the baseline of the same report: method a's success over method b's."""
    return success[a] / success[b] if success.get(a) is not None and success.get(b) else None


if __name__ == "__main__":
    main()
