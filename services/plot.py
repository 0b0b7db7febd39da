"""``trend plot``: success vs env steps (mean +- std over seeds) and clean-label ratio over training."""

from __future__ import annotations

import csv
import json
from pathlib import Path

import numpy as np


def _config_value(cfg: dict, dotted: str):
    from trend_core.config import RENAMED, ConfigError, migrate_stored

    if dotted in RENAMED:
        raise ConfigError(f"config key '{dotted}' was renamed '{RENAMED[dotted]}'")
    node = migrate_stored(cfg)  # an older run's config under today's names
    for part in dotted.split("."):
        node = node[part]
    return node


def load_run(run: Path) -> dict:
    cfg = json.loads((run / "config.json").read_text())
    provenance = cfg.pop("provenance", None)  # commit, versions, host, device (absent in older runs)
    evals = []
    if (run / "eval.csv").exists():
        with open(run / "eval.csv") as f:
            evals = [(int(r["env_steps"]), float(r["success_rate"])) for r in csv.DictReader(f)]
    clean, clean_last_epoch = [], []
    if (run / "metrics.jsonl").exists():
        for line in (run / "metrics.jsonl").read_text().splitlines():
            rec = json.loads(line)
            if rec.get("kind") == "reward" and rec.get("clean_ratio") is not None:
                clean.append((int(rec["env_steps"]), float(rec["clean_ratio"])))
                if rec.get("clean_ratio_last_epoch") is not None:
                    clean_last_epoch.append((int(rec["env_steps"]), float(rec["clean_ratio_last_epoch"])))
    return {"config": cfg, "provenance": provenance, "eval": evals, "clean": clean,
            "clean_last_epoch": clean_last_epoch}


def _mean_std(curves: list[list[tuple[int, float]]]) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Align curves on the env steps they share (runs of one method evaluate at the same steps)."""
    steps = sorted(set.intersection(*[{s for s, _ in c} for c in curves])) if curves else []
    vals = np.array([[dict(c)[s] for s in steps] for c in curves]) if steps else np.zeros((0, 0))
    return np.array(steps), vals.mean(0) if len(steps) else vals, vals.std(0) if len(steps) else vals


def plot_runs(runs: list[Path], out: Path, group_by: str = "run") -> dict:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    groups: dict[str, list[dict]] = {}
    for r in runs:
        data = load_run(r)
        groups.setdefault(str(_config_value(data["config"], group_by)), []).append(data)
    fig, (ax1, ax2) = plt.subplots(1, 2, figsize=(11, 4))
    summary = {}
    for i, (name, items) in enumerate(groups.items()):
        color = f"C{i % 10}"  # one colour per group in both panels
        steps, m, s = _mean_std([d["eval"] for d in items if d["eval"]])
        if len(steps) == 1:  # one evaluation: a fixed policy (BC only), drawn as a level across the plot
            ax1.axhline(100 * m[0], ls="--", color=color, label=f"{name} (n={len(items)}, fixed policy)")
            ax1.axhspan(100 * (m[0] - s[0]), 100 * (m[0] + s[0]), color=color, alpha=0.1)
        elif len(steps):
            ax1.plot(steps, 100 * m, color=color, label=f"{name} (n={len(items)})")
            ax1.fill_between(steps, 100 * (m - s), 100 * (m + s), color=color, alpha=0.2)
        cs, cm, cstd = _mean_std([d["clean"] for d in items if d["clean"]])
        if len(cs):
            ax2.plot(cs, 100 * cm, color=color, label=name)
            ax2.fill_between(cs, 100 * (cm - cstd), 100 * (cm + cstd), color=color, alpha=0.2)
        summary[name] = {"seeds": len(items),
                         "final_success": float(m[-1]) if len(steps) else None,
                         "final_success_std": float(s[-1]) if len(steps) else None,
                         "fixed_policy": len(steps) == 1,
                         "mean_clean_ratio": float(np.mean(cm)) if len(cs) else None}
    ax1.set(xlabel="env steps", ylabel="success rate (%)", title="Success (mean ± std over seeds)")
    ax2.set(xlabel="env steps", ylabel="clean labels trained on (%)", title="Clean-label ratio")
    for ax in (ax1, ax2):
        ax.grid(alpha=0.3)
        if ax.get_legend_handles_labels()[0]:  # a panel with no curve (BC/oracle: no labels) has no legend
            ax.legend(fontsize=8)
    fig.tight_layout()
    out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out, dpi=120)
    return {"plot": str(out), "groups": summary}
