"""Offline label-denoising benchmark (the paper's Figure 5, right).

A fixed pool of Hammer segments from expert, noisy-expert and random rollouts; pairs labelled by
the scripted teacher at eps in {0.2, 0.3, 0.4}; each selector trained on identical data and seeds
for the same fixed number of epochs (no early stop). Reports, per selector and eps:

  clean_ratio  share of the (model, pair) slots actually trained on whose target is correct
  heldout_acc  ensemble accuracy on held-out pairs with their true (noise-free) preference

The baseline is ``none`` (PEBBLE: no selection), trained in the same run.

``--checkpoint`` replaces the synthetic pool with a run's own labelled pairs (what its teacher said
and the truth, from a `trend train` / `trend up` checkpoint): each selector trains fresh models on
exactly those labels with the run's reward settings, and the held-out score becomes how well r_hat
ranks the run's segment pool by true return. It answers "what would another selector have made of
the labels this run actually got". ``--replay`` re-runs the run's reward rounds instead: round r
trains (fresh models if the run used them, the run's early stop) on the first r * query.per_round labels
in the order they arrived, so the clean ratio is counted as the learner counts it online — minutes
per schedule instead of a whole learning run. Its first model seed is the run's, so with the run's own
settings it retraces the run's rounds exactly; with other settings, queries do not follow the
replayed models (they are the run's own), so it estimates that schedule's online figure.

    python bench/denoise.py --quick         # < 1 minute
    python bench/denoise.py                 # the full protocol (see README)
    python bench/denoise.py --checkpoint runs/x/checkpoints/ckpt_000015000.pt --variants none tri
    python bench/denoise.py --checkpoint runs/x/checkpoints/ckpt_000020000.pt --replay --variants tri

``--labels`` trains on an exported label set (`trend labels export`) instead: its pairs with a
preference, 20% of those with a strict true preference held out (fixed seed) and scored against it.

    python bench/denoise.py --labels labels.parquet --variants none tri
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from trend_core.config import (  # noqa: E402
    ConfigError,
    RewardConfig,
    SelectionConfig,
    TeacherConfig,
    migrate_stored,
    parse_overrides,
)
from trend_core.demos import rollout_expert  # noqa: E402
from trend_core.envs import MetaWorldEnv  # noqa: E402
from trend_core.queries import SegmentPool  # noqa: E402
from trend_core.reward import RewardEnsemble, ranking_agreement  # noqa: E402
from trend_core.reward_training import PreferenceDataset, RewardTrainer  # noqa: E402
from trend_core.runfolder import RunFolder  # noqa: E402
from trend_core.teacher import ScriptedTeacher, rational_label  # noqa: E402

# Selector variants: the paper's four, and the options beyond the paper ([selection] keys).
VARIANTS: dict[str, dict] = {
    "none": {"method": "none"},
    "self": {"method": "self"},
    "tri": {"method": "tri"},
    "rime": {"method": "rime"},
    # keep what the peer does not confidently contradict (P(label) >= 0.2) instead of a fixed share
    "tri+thr": {"method": "tri", "keep_threshold": 0.2},
    # judge each pair by the model that never trains on it (no memorised noisy labels), P >= 0.3
    "tri+holdout": {"method": "tri", "holdout": True, "keep_threshold": 0.3},
    "tri+warmup": {"method": "tri", "keep_rate_warmup_epochs": 5},
    "tri+warmup+g0.5": {"method": "tri", "keep_rate_warmup_epochs": 5, "keep_rate": 0.5},
    "tri+auto": {"method": "tri", "keep_rate_auto": True, "keep_rate_warmup_epochs": 2},
    "tri+agree": {"method": "tri", "agree": True},
    "tri+flip": {"method": "tri", "flip_confident": 0.9, "keep_rate_warmup_epochs": 2},
}


def split_overrides(overrides: dict) -> tuple[dict, dict]:
    """``--set`` keys into ([reward] settings, [selection] settings); anything else is an error."""
    reward, selection = {}, {}
    for key, value in overrides.items():
        if key in SelectionConfig.model_fields:
            selection[key] = value
        elif key in RewardConfig.model_fields:
            reward[key] = value
        else:
            raise ConfigError(f"--set: {key!r} is neither a [reward] nor a [selection] setting "
                              "(e.g. --set keep_rate=0.5)")
    return reward, selection
DEFAULT_VARIANTS = ["none", "self", "tri", "rime", "tri+thr", "tri+holdout"]


def random_rollout(env: MetaWorldEnv, rng: np.random.Generator):
    obs = env.reset()
    obs_l, act_l, rew_l, done = [obs], [], [], False
    while not done:
        a = rng.uniform(-1, 1, env.act_dim).astype(np.float32)
        obs, r, _, done = env.step(a)
        obs_l.append(obs)
        act_l.append(a)
        rew_l.append(r)
    return np.stack(obs_l), np.stack(act_l), np.asarray(rew_l, np.float32)


def build_pool(task: str, episodes_per_kind: int, seg_len: int, seed: int) -> dict[str, np.ndarray]:
    """Segments (obs, act, true rewards) from expert, noisy-expert (sigma 0.5, 1.0) and random play;
    ``episode`` tells which rollout each segment came from (for the held-out split)."""
    rng = np.random.default_rng(seed)
    env = MetaWorldEnv(task, seed)
    obs_s, act_s, rew_s, kind_s, ep_s = [], [], [], [], []
    episode = 0
    kinds = [("expert", 0.0), ("noisy0.5", 0.5), ("noisy1.0", 1.0), ("random", None)]
    for ki, (_name, noise) in enumerate(kinds):
        for _ in range(episodes_per_kind):
            if noise is None:
                obs, act, rew = random_rollout(env, rng)
            else:
                obs, act, rew, _ = rollout_expert(task, seed, noise=noise, rng=rng, env=env)
            for t0 in range(0, len(act) - seg_len + 1, seg_len):
                obs_s.append(obs[t0:t0 + seg_len])
                act_s.append(act[t0:t0 + seg_len])
                rew_s.append(rew[t0:t0 + seg_len])
                kind_s.append(ki)
                ep_s.append(episode)
            episode += 1
    env.close()
    return {"obs": np.stack(obs_s).astype(np.float32), "act": np.stack(act_s).astype(np.float32),
            "rew": np.stack(rew_s).astype(np.float32), "kind": np.asarray(kind_s), "episode": np.asarray(ep_s)}


def make_pairs(pool: dict[str, np.ndarray], candidates: np.ndarray, n: int, rng: np.random.Generator) -> np.ndarray:
    """n pairs of distinct segments (indices drawn from ``candidates``) with a strict true preference."""
    out = []
    ret = pool["rew"].sum(1)
    while len(out) < n:
        a, b = candidates[rng.integers(0, len(candidates), 2)]
        if a != b and ret[a] != ret[b]:
            out.append((a, b))
    return np.asarray(out)


def gather(pool, pairs):
    obs = np.stack([pool["obs"][pairs[:, 0]], pool["obs"][pairs[:, 1]]], 1)
    act = np.stack([pool["act"][pairs[:, 0]], pool["act"][pairs[:, 1]]], 1)
    return obs, act


def run_one(variant: dict, pool, train_pairs, y, y_true, held, held_y, epochs: int, hidden: int,
            seed: int, bf16: bool) -> dict[str, float]:
    cfg = RewardConfig(hidden=hidden, epochs=epochs, early_stop_acc=1.0, bf16=bf16)
    torch.manual_seed(seed)
    ens = RewardEnsemble(pool["obs"].shape[-1], pool["act"].shape[-1], cfg.ensemble_size, cfg.hidden,
                         cfg.layers, seed)
    trainer = RewardTrainer(ens, cfg, SelectionConfig(**variant), torch.device("cpu"), seed)
    obs, act = gather(pool, train_pairs)
    data = PreferenceDataset(obs.shape[-1], act.shape[-1], obs.shape[2], len(y))
    data.add(obs, act, y, y_true)
    stats = trainer.train_round(data, epochs=epochs, early_stop_acc=1.0)
    ho, ha = gather(pool, held)
    return {"clean_ratio": stats.clean_ratio, "heldout_acc": trainer.accuracy(ho, ha, held_y),
            "selected_frac": stats.selected_frac}


def main(argv: list[str] | None = None) -> dict:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--quick", action="store_true", help="small version, under a minute")
    p.add_argument("--task", default="hammer-v3")
    p.add_argument("--pairs", type=int, default=2000)
    p.add_argument("--heldout", type=int, default=2000)
    p.add_argument("--epochs", type=int, help="epochs per selector (default 15; with --checkpoint the run's)")
    p.add_argument("--hidden", type=int, default=256)
    p.add_argument("--seeds", type=int, default=3)
    p.add_argument("--episodes-per-kind", type=int, default=15)
    p.add_argument("--eps", type=float, nargs="+", default=[0.2, 0.3, 0.4])
    p.add_argument("--variants", nargs="+", default=DEFAULT_VARIANTS, choices=list(VARIANTS))
    p.add_argument("--fp32", action="store_true", help="no bf16 autocast")
    p.add_argument("--plot", default="bench/results/denoise.png")
    p.add_argument("--threads", type=int, default=0)
    p.add_argument("--checkpoint", help="train on this run checkpoint's labelled pairs instead (see above)")
    p.add_argument("--first", type=int, help="with --checkpoint: only the first N labelled pairs")
    p.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                   help="with --checkpoint: a [reward] or [selection] setting for every variant, "
                        "e.g. --set keep_rate=0.5")
    p.add_argument("--replay", action="store_true",
                   help="with --checkpoint: re-run the run's reward rounds on its label stream (see above)")
    p.add_argument("--labels", help="train on an exported label set (trend labels export) instead (see above)")
    args = p.parse_args(argv)
    if args.checkpoint and not Path(args.checkpoint).is_file():
        p.error(f"--checkpoint: no such file: {args.checkpoint}")
    if args.first is not None and args.first < 1:
        p.error(f"--first must be at least 1 (got {args.first})")
    if (args.replay or args.set) and not args.checkpoint:
        p.error("--replay and --set need --checkpoint")
    try:
        args.overrides = parse_overrides(args.set)
        args.reward_set, args.selection_set = split_overrides(args.overrides)
    except ConfigError as e:
        p.error(str(e))
    if args.threads:
        torch.set_num_threads(args.threads)
    if args.checkpoint:
        return main_checkpoint(args)
    if args.labels:
        return main_labels(args)
    args.epochs = args.epochs or 15
    if args.quick:
        args.pairs, args.heldout, args.epochs, args.hidden, args.seeds, args.episodes_per_kind = \
            500, 500, 6, 64, 1, 4
        args.variants = [v for v in args.variants if v in ("none", "tri", "rime", "tri+holdout")]
    t0 = time.time()
    pool = build_pool(args.task, args.episodes_per_kind, 50, seed=123)
    print(f"pool: {len(pool['rew'])} segments of 50 steps from {4 * args.episodes_per_kind} episodes "
          f"({time.time() - t0:.1f}s)", file=sys.stderr)
    rng = np.random.default_rng(0)
    # Held-out pairs come from rollouts never seen in training (every 4th episode of each kind).
    held_mask = pool["episode"] % 4 == 3
    train_pairs = make_pairs(pool, np.flatnonzero(~held_mask), args.pairs, rng)
    held = make_pairs(pool, np.flatnonzero(held_mask), args.heldout, rng)
    ret = pool["rew"].sum(1)
    y_true = rational_label(ret[train_pairs[:, 0]], ret[train_pairs[:, 1]])
    held_y = rational_label(ret[held[:, 0]], ret[held[:, 1]])

    raw: dict[str, dict[str, list[dict]]] = {v: {} for v in args.variants}
    for eps in args.eps:
        for seed in range(args.seeds):
            teacher = ScriptedTeacher(TeacherConfig(eps=eps), np.random.default_rng([seed, int(eps * 100)]))
            labels = teacher.label(pool["rew"][train_pairs[:, 0]], pool["rew"][train_pairs[:, 1]])
            for v in args.variants:
                t = time.time()
                r = run_one(VARIANTS[v], pool, train_pairs, labels.y, y_true, held, held_y, args.epochs,
                            args.hidden, seed, not args.fp32)
                raw[v].setdefault(f"{eps:g}", []).append(r)
                print(f"eps={eps:g} seed={seed} {v:14s} clean={r['clean_ratio']:.3f} "
                      f"heldout={r['heldout_acc']:.3f} kept={r['selected_frac']:.2f} ({time.time() - t:.1f}s)",
                      file=sys.stderr)
    summary = {v: {e: {"clean_ratio": float(np.mean([r["clean_ratio"] for r in rs])),
                       "clean_ratio_std": float(np.std([r["clean_ratio"] for r in rs])),
                       "heldout_acc": float(np.mean([r["heldout_acc"] for r in rs])),
                       "heldout_acc_std": float(np.std([r["heldout_acc"] for r in rs]))}
                   for e, rs in per_eps.items()} for v, per_eps in raw.items()}
    print_table(summary, args)
    if args.plot:
        plot(summary, args.plot)
    top = f"{max(args.eps):g}"
    out = {**summary, "settings": {"task": args.task, "pairs": args.pairs, "heldout": args.heldout,
                                  "epochs": args.epochs, "hidden": args.hidden, "seeds": args.seeds,
                                  "bf16": not args.fp32, "quick": args.quick}}
    if "tri" in summary and "none" in summary:
        # ratio: tri's clean-label ratio over the no-selection baseline's at the highest noise.
        out["ratio"] = summary["tri"][top]["clean_ratio"] / summary["none"][top]["clean_ratio"]
    print(json.dumps(out))
    return out


def main_labels(args) -> dict:
    """Every selector on the labelled pairs of a `trend labels export` file (y = P(sigma_1) of its label)."""
    import pyarrow.parquet as pq

    def arr(a, dtype=np.float32):
        return np.asarray(a["values"], dtype).reshape(a["shape"])

    rows = [r for r in pq.read_table(args.labels, columns=["seg0", "seg1", "label"]).to_pylist()
            if r["label"] is not None and r["label"]["y"] is not None]
    if not rows:
        raise SystemExit(f"{args.labels}: no labelled pairs")
    segs = [s for r in rows for s in (r["seg0"], r["seg1"])]  # segment 2i is pair i's sigma_0
    pool = {"obs": np.stack([arr(s["obs"])[:-1] for s in segs]), "act": np.stack([arr(s["actions"]) for s in segs]),
            "rew": np.stack([arr(s["rewards"]) for s in segs])}
    pairs = np.arange(2 * len(rows)).reshape(-1, 2)
    ret = pool["rew"].sum(1)
    y = np.array([r["label"]["y"] for r in rows], np.float32)
    y_true = rational_label(ret[pairs[:, 0]], ret[pairs[:, 1]]).astype(np.float32)
    strict = np.flatnonzero(ret[pairs[:, 0]] != ret[pairs[:, 1]])
    held_idx = np.random.default_rng(5).choice(strict, max(1, len(strict) // 5), replace=False) if len(strict) else []
    train = np.setdiff1d(np.arange(len(rows)), held_idx)
    decided = y_true != 0.5
    noise = float((y[decided] != y_true[decided]).mean()) if decided.any() else None
    epochs, seeds = (6, 1) if args.quick else (args.epochs or 15, args.seeds)
    print(f"{args.labels}: {len(rows)} labelled pairs, label noise {noise}, {len(held_idx)} held out",
          file=sys.stderr)
    summary = {}
    for v in args.variants:
        runs = [run_one(VARIANTS[v], pool, pairs[train], y[train], y_true[train], pairs[held_idx], y_true[held_idx],
                        epochs, args.hidden, seed, not args.fp32) for seed in range(seeds)]
        summary[v] = {k: float(np.mean([r[k] for r in runs])) for k in ("clean_ratio", "heldout_acc")}
        print(f"{v:16s} clean={summary[v]['clean_ratio']:.3f} held-out={summary[v]['heldout_acc']:.3f}",
              file=sys.stderr)
    out = {"bench": "denoise", "labels": str(args.labels), "pairs": len(rows), "train": int(len(train)),
           "heldout": int(len(held_idx)), "label_noise": noise, "epochs": epochs, "seeds": seeds, "variants": summary}
    print(json.dumps(out))
    return out


def main_checkpoint(args) -> dict:
    """Every selector on one run's real labels: fresh models, the run's reward settings, the run's pool."""
    ck = RunFolder.load_checkpoint(Path(args.checkpoint))
    run_cfg = migrate_stored(ck["config"])  # under today's key names, whatever version wrote it
    learner, run_reward, run_selection = ck["learner"], dict(run_cfg["reward"]), dict(run_cfg["selection"])
    prefs = learner["prefs"]
    n = len(prefs["y"]) if args.first is None else min(args.first, len(prefs["y"]))
    if args.quick:
        n, args.seeds = min(n, 300), 1
    demo_all = np.asarray(prefs.get("demo", np.zeros(len(prefs["y"]), bool)), bool)[:n]
    known = (prefs["y"][:n] >= 0) & ~np.isnan(prefs["y_true"][:n])  # answered pairs whose truth is known
    # A replay keeps a run's demo pairs (reward.demo_pairs) where the run had them, between its rounds'
    # labels: they carry no truth, but the run trained on them. One round on all labels leaves them out.
    keep = known | demo_all if args.replay else known
    obs, act, y, y_true, demo = (a[:n][keep] for a in (*(prefs[k] for k in ("obs", "act", "y", "y_true")), demo_all))
    if args.replay and demo.any():
        print(f"{args.checkpoint}: replaying with the run's {int(demo.sum())} demo pairs", file=sys.stderr)
    if not len(y):
        raise SystemExit(f"{args.checkpoint}: no labelled pairs with a known true preference")
    epochs = 6 if args.quick else (args.epochs or run_reward["epochs"])
    pool = SegmentPool()
    pool.load_state_dict(learner["pool"])
    ids = pool.ids()
    pick = np.random.default_rng(5).choice(ids, min(400, len(ids)), replace=False)
    pool_obs, pool_act = pool.stack(pick)
    pool_true = np.array([pool.get(int(i)).true_return for i in pick])
    decided = (y_true != 0.5) & ~demo
    noise = float((y[decided] != y_true[decided]).mean())
    print(f"{args.checkpoint}: {int((~demo).sum())} labelled pairs, label noise {noise:.3f}, "
          f"pool {len(pick)} segments, {epochs} epochs", file=sys.stderr)
    summary: dict[str, dict] = {}
    run_seed = int(ck["config"]["train"]["seed"])
    for v in args.variants:
        runs = []
        for i in range(args.seeds):
            # A replay's first model seed is the run's own: with the run's settings it retraces the
            # run's rounds exactly (same initialisations, same minibatch orders, same labels).
            seed = run_seed + i if args.replay else i
            if args.replay:  # the run's schedule as it ran: its early stop, its re-initialisation
                cfg = RewardConfig(**{**run_reward, "epochs": epochs, "bf16": run_reward["bf16"] and not args.fp32,
                                      **args.reward_set})
            else:  # one round on every label, early stop off so every variant trains as long
                cfg = RewardConfig(**{**run_reward, "epochs": epochs, "early_stop_acc": 1.0, "bf16": not args.fp32,
                                      "reinit_each_round": False, **args.reward_set})
            sel = SelectionConfig(**{**run_selection, **VARIANTS[v], **args.selection_set})
            torch.manual_seed(seed)
            ens = RewardEnsemble(obs.shape[-1], act.shape[-1], cfg.ensemble_size, cfg.hidden, cfg.layers, seed,
                                 cfg.use_action)
            trainer = RewardTrainer(ens, cfg, sel, torch.device("cpu"), seed)
            data = PreferenceDataset(obs.shape[-1], act.shape[-1], obs.shape[2], len(y))
            t = time.time()
            if args.replay:
                rounds = replay_rounds(trainer, data, obs, act, y, y_true, int(run_cfg["query"]["per_round"]), demo)
                stats = rounds[-1]
            else:
                data.add(obs, act, y, y_true)
                stats = trainer.train_round(data)
                rounds = [stats]
            with torch.no_grad():
                pred = ens.reward(torch.as_tensor(pool_obs), torch.as_tensor(pool_act)).sum(-1).numpy()
            rank_acc, _ = ranking_agreement(pool_true, pred)
            # Over several rounds "clean" is the learner's online figure: the mean of the rounds' ratios.
            runs.append({"clean_ratio": float(np.mean([r.clean_ratio for r in rounds])),
                         "clean_ratio_last_epoch": float(np.mean([r.clean_ratio_last_epoch for r in rounds])),
                         "clean_ratio_last_round": stats.clean_ratio,
                         "pool_rank_acc": rank_acc, "epoch_clean_ratio": stats.epoch_clean_ratio,
                         "round_clean_ratio": [round(r.clean_ratio, 4) for r in rounds]})
            print(f"seed={seed} {v:16s} clean={runs[-1]['clean_ratio']:.3f} "
                  f"last-epoch={runs[-1]['clean_ratio_last_epoch']:.3f} pool-rank={rank_acc:.3f} "
                  f"rounds={runs[-1]['round_clean_ratio']} ({time.time() - t:.1f}s)", file=sys.stderr)
        keys = ("clean_ratio", "clean_ratio_last_epoch", "clean_ratio_last_round", "pool_rank_acc")
        summary[v] = {k: float(np.mean([r[k] for r in runs])) for k in keys}
        if not args.replay:  # one round: every epoch's ratio (a replay's rounds stop at different epochs)
            summary[v]["epoch_clean_ratio"] = np.mean([r["epoch_clean_ratio"] for r in runs], 0).round(4).tolist()
        summary[v]["round_clean_ratio"] = np.mean([r["round_clean_ratio"] for r in runs], 0).round(4).tolist()
    print(f"\n{'variant':16s} {'clean':>6s} {'last epoch':>11s} {'last round':>11s} {'pool rank':>10s}"
          f"{'  (means over rounds)' if args.replay else ''}", file=sys.stderr)
    for v, r in summary.items():
        print(f"{v:16s} {r['clean_ratio']:6.3f} {r['clean_ratio_last_epoch']:11.3f} "
              f"{r['clean_ratio_last_round']:11.3f} {r['pool_rank_acc']:10.3f}", file=sys.stderr)
    out = {"bench": "denoise", "checkpoint": str(args.checkpoint), "pairs": int((~demo).sum()),
           "demo_pairs": int(demo.sum()), "label_noise": noise,
           "epochs": epochs, "seeds": args.seeds, "replay": args.replay, "set": args.overrides,
           "variants": summary}
    if "tri" in summary and "none" in summary:
        out["ratio"] = summary["tri"]["clean_ratio"] / summary["none"]["clean_ratio"]
    print(json.dumps(out))
    return out


def replay_rounds(trainer: RewardTrainer, data: PreferenceDataset, obs: np.ndarray, act: np.ndarray,
                  y: np.ndarray, y_true: np.ndarray, batch: int, demo: np.ndarray | None = None) -> list:
    """The learner's reward rounds on a recorded label stream: one round on everything so far after
    each round's pairs (the trainer re-initialises or carries its models as its config says).
    A round is its labels, then its demo pairs (reward.demo_pairs, marked in ``demo``), so a label
    after a demo pair opens the next round. The checkpoint does not record round boundaries
    otherwise: labels alone are cut every ``batch``, so a run whose rounds lost queries (timeouts,
    skipped pairs) is replayed close to its rounds, not exactly them."""
    demo = np.zeros(len(y), bool) if demo is None else demo
    ends = []
    labels = demos = 0
    for i in range(len(y)):
        if not demo[i] and (demos or labels == batch):
            ends.append(i)
            labels = demos = 0
        labels, demos = labels + (not demo[i]), demos + bool(demo[i])
    rounds = []
    for start, stop in zip([0, *ends], [*ends, len(y)], strict=True):
        sl = slice(start, stop)
        data.add(obs[sl], act[sl], y[sl], y_true[sl], demo[sl])
        rounds.append(trainer.train_round(data))
    return rounds


def print_table(summary: dict, args) -> None:
    eps_keys = [f"{e:g}" for e in args.eps]
    print(f"\nclean-label ratio / held-out accuracy ({args.pairs} pairs, {args.epochs} epochs, "
          f"{args.seeds} seeds, hidden {args.hidden})", file=sys.stderr)
    print("variant         " + "".join(f"  eps={e:<12s}" for e in eps_keys), file=sys.stderr)
    for v, per in summary.items():
        cells = "".join(f"  {per[e]['clean_ratio']:.3f}/{per[e]['heldout_acc']:.3f}  " for e in eps_keys)
        print(f"{v:16s}{cells}", file=sys.stderr)


def plot(summary: dict, path: str) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, 2, figsize=(10, 3.8))
    for v, per in summary.items():
        eps = sorted(per, key=float)
        xs = [float(e) * 100 for e in eps]
        for ax, key in zip(axes, ("clean_ratio", "heldout_acc"), strict=True):
            m = np.array([per[e][key] for e in eps]) * 100
            s = np.array([per[e][key + "_std"] for e in eps]) * 100
            style = {"lw": 2.5} if v in ("tri", "none") else {"lw": 1.2, "ls": "--"}
            ax.plot(xs, m, marker="o", label=v, **style)
            ax.fill_between(xs, m - s, m + s, alpha=0.15)
    axes[0].set_title("Clean label ratio of trained-on pairs (Hammer)")
    axes[1].set_title("Held-out preference accuracy")
    for ax in axes:
        ax.set_xlabel("label noise eps (%)")
        ax.set_ylabel("%")
        ax.grid(alpha=0.3)
    axes[1].legend(fontsize=7)
    fig.tight_layout()
    Path(path).parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=120)


if __name__ == "__main__":
    main()
