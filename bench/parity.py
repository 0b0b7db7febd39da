"""Parity over seeds: `trend up` (one lockstep actor) against `trend train`, same config and seed.

The schedule is proven exact in tests/test_parity.py (same rounds at the same env steps, same labels,
the final policy evaluated in both). The returns cannot be compared run against run: the actor draws
its action noise from its own generator, so a service run and a reference run of one seed are two
draws, and one `trend train` seed's mean return is already ~14% away from the next seed's. This
benchmark compares the two *distributions*: per seed, the mean true return of the training episodes
and the reward model's fit in both, then the means over seeds, their ratio, and the seed-to-seed
spread of each side beside it (the yardstick for the ratio).

    python bench/parity.py --quick            # 1 seed, < 1 minute
    python bench/parity.py --seeds 0 1 2 3 4 5 6 7
"""

from __future__ import annotations

import argparse
import json
import tempfile
import time
from pathlib import Path

import numpy as np
from _common import emit

from services.config import load_service_config
from services.launcher import Launcher
from tests.svc_helpers import write_config
from trend_core.driver import Trainer
from trend_core.runfolder import RunFolder

# The parity test's own tiny run (tests/svc_helpers.py: 100-step episodes, 32-unit nets), with one
# lockstep actor, so this measures exactly what tests/test_parity.py checks, seed by seed.
SLACK, LABEL_TIMEOUT_S = 20, 30


def _records(path: Path, kind: str) -> list[dict]:
    out = []
    for line in path.read_text().splitlines():
        rec = json.loads(line)
        if rec["kind"] == kind:
            out.append(rec)
    return out


def one_seed(seed: int, steps: int, root: Path) -> dict:
    conf = write_config(root / f"s{seed}.toml", run="parity", steps=steps, slack=SLACK, label_timeout=LABEL_TIMEOUT_S,
                        reward_training="inline")
    t0 = time.time()
    la = Launcher(str(conf), root / f"up{seed}", actors=1, steps=steps, extra_env={"MUJOCO_GL": "egl"},
                  overrides=[f"train.seed={seed}"])
    rc = la.run(display=False, max_wall_s=600)
    if rc != 0:
        raise RuntimeError(f"trend up exited {rc} for seed {seed}; logs in {la.run_dir / 'logs'}")
    up_s = time.time() - t0
    t0 = time.time()
    tr = Trainer(load_service_config(conf, environ={}, overrides={"train": {"seed": seed}}), root / f"train{seed}",
                 progress=False)
    tr.train()
    tr.close()
    train_s = time.time() - t0
    up_m, train_m = la.run_dir / "metrics.jsonl", RunFolder(root / f"train{seed}").path / "metrics.jsonl"
    out = {"seed": seed, "up_wall_s": round(up_s, 1), "train_wall_s": round(train_s, 1)}
    for side, m in (("up", up_m), ("train", train_m)):
        out[f"return_{side}"] = float(np.mean([r["episode_return"] for r in _records(m, "train")]))
        out[f"reward_acc_{side}"] = float(np.mean([r["reward_acc"] for r in _records(m, "reward")]))
        out[f"labels_{side}"] = int(_records(m, "reward")[-1]["labels_total"])
    return out


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--quick", action="store_true", help="one seed")
    p.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2, 3, 4, 5, 6, 7])
    p.add_argument("--steps", type=int, default=1500)
    p.add_argument("--json", type=Path, default=None, help="also write the result here")
    a = p.parse_args()
    seeds = [0] if a.quick else a.seeds
    rows = []
    with tempfile.TemporaryDirectory(prefix="trend-parity-") as tmp:
        for s in seeds:
            rows.append(one_seed(s, a.steps, Path(tmp)))
            print(json.dumps(rows[-1]), flush=True)
    up = np.array([r["return_up"] for r in rows])
    tr = np.array([r["return_train"] for r in rows])
    res = {
        "bench": "parity", "steps": a.steps, "seeds": seeds, "runs": rows,
        "return_up_mean": float(up.mean()), "return_train_mean": float(tr.mean()),
        # The headline: mean return of `trend up` over seeds against `trend train`'s (1.0 = equal).
        "ratio": float(up.mean() / tr.mean()),
        # The yardsticks: each side's seed-to-seed spread (std / mean), and the per-seed ratios.
        "spread_up": float(up.std(ddof=1) / up.mean()) if len(seeds) > 1 else None,
        "spread_train": float(tr.std(ddof=1) / tr.mean()) if len(seeds) > 1 else None,
        "ratio_per_seed": [float(u / t) for u, t in zip(up, tr, strict=True)],
        "reward_acc_diff_mean": float(np.mean([r["reward_acc_up"] - r["reward_acc_train"] for r in rows])),
        "labels_equal": all(r["labels_up"] == r["labels_train"] for r in rows),
    }
    if a.json:
        a.json.write_text(json.dumps(res, indent=1) + "\n")
    emit(res)


if __name__ == "__main__":
    main()
