"""Does sac.reward_pessimism's spread term follow or fight the true reward? A diagnostic on saved runs.

For each run checkpoint: r̂'s members on the segment pool's steps (the last 100 episodes: the states
the policy now visits), each member standardised by the (shift, scale) the learner last computed over
its replay buffer, as SAC's reward sees them. Reports the correlation with the simulator's per-step
reward (and per 50-step segment) of the pessimistic reward (mean − β × spread of the standardised
members) and of the spread itself, and how closely the members agree. The baseline is what SAC trains
on without the term, the plain ensemble mean (β = 0), on the same steps. It reads the simulator's
reward only to score; nothing is trained.

    python bench/reward_spread.py --quick runs/x/trend_button-press-v3_eps0.3_s0
    python bench/reward_spread.py runs/x/trend_... runs/y/pebble_...   # every 20k checkpoint from 30k
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np
import torch
from _common import emit

from trend_core.config import migrate_stored
from trend_core.queries import SegmentPool
from trend_core.reward import RewardEnsemble, pessimistic, standardised
from trend_core.runfolder import RunFolder


def _corr(a: np.ndarray, b: np.ndarray) -> float:
    return float(np.corrcoef(a, b)[0, 1])


class SacView:
    """A checkpoint's reward models as SAC saw them: the plain ensemble mean (what SAC trains on
    without the term), the pessimistic reward (with it: the learner's own ``pessimistic``) and the
    members standardised by the learner's last (shift, scale) over its replay."""

    def __init__(self, learner: dict, cfg: dict):
        w0 = learner["ensemble"]["layers.0.weight"]  # (K, in, out)
        self.k, act_dim = w0.shape[0], learner["replay"]["act"].shape[1]
        rc = cfg["reward"]
        use_action = rc.get("use_action", True)
        obs_dim = learner["replay"]["obs"].shape[1]
        self.ens = RewardEnsemble(obs_dim, act_dim, self.k, rc["hidden"], rc["layers"], 0, use_action)
        self.ens.load_state_dict(learner["ensemble"])
        norm = learner["member_norm"]
        self.norm = None if norm is None else torch.as_tensor(norm)
        # a run without the term: what beta = 1 would have given it
        self.beta = float(cfg["sac"].get("reward_pessimism", 0.0)) or 1.0

    @torch.no_grad()
    def __call__(self, obs: np.ndarray, act: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        r = self.ens(torch.as_tensor(obs), torch.as_tensor(act))  # (K, N): every member, one pass
        return (r.mean(0).numpy(), pessimistic(r, self.beta, self.norm).numpy(),
                standardised(r, self.norm).numpy())


def probe(path: Path) -> dict:
    ck = RunFolder.load_checkpoint(path)
    learner = ck["learner"]
    view = SacView(learner, migrate_stored(ck["config"]))
    pool = SegmentPool()
    pool.load_state_dict(learner["pool"])
    segs = [pool.get(int(i)) for i in pool.ids()]
    true = np.concatenate([s.rewards for s in segs])
    mean, pess, z = view(np.concatenate([s.obs[:-1] for s in segs]), np.concatenate([s.actions for s in segs]))
    spread = z.std(0, ddof=1)  # the spread the pessimistic reward subtracts (torch's unbiased std)
    h = segs[0].length
    seg = lambda x: x.reshape(-1, h).sum(1)  # noqa: E731
    return {"checkpoint": str(path), "env_steps": int(learner["counters"]["env_steps"]), "steps": len(true),
            "beta": view.beta, "corr_mean": _corr(mean, true), "corr_pessimistic": _corr(pess, true),
            "corr_spread": _corr(spread, true), "seg_corr_mean": _corr(seg(mean), seg(true)),
            "seg_corr_pessimistic": _corr(seg(pess), seg(true)), "seg_corr_spread": _corr(seg(spread), seg(true)),
            "spread_mean": float(spread.mean()),
            "member_agreement": float(np.mean([_corr(z[i], z[j]) for i in range(view.k)
                                               for j in range(i + 1, view.k)]))}


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("runs", nargs="+", help="run folders (holding checkpoints/)")
    p.add_argument("--quick", action="store_true", help="one checkpoint per run: its latest")
    p.add_argument("--every", type=int, default=20_000, help="checkpoints every this many env steps, from 30k")
    args = p.parse_args()
    torch.set_num_threads(1)
    rows = []
    for run in map(Path, args.runs):
        cks = sorted(run.glob("checkpoints/ckpt_*.pt"))
        if not cks:
            sys.exit(f"{run}: no checkpoints/ckpt_*.pt")
        steps = {c: int(c.stem.split("_")[1]) for c in cks}
        every = [c for c in cks if steps[c] >= 30_000 and (steps[c] - 30_000) % args.every == 0]
        pick = cks[-1:] if args.quick else every
        for c in pick:
            r = probe(c)
            rows.append({"run": run.name, **r})
            print(f"{run.name[:36]:36s} {r['env_steps'] // 1000:4d}k  step corr: mean {r['corr_mean']:.3f} "
                  f"pessimistic {r['corr_pessimistic']:.3f} spread {r['corr_spread']:+.3f} | segment: mean "
                  f"{r['seg_corr_mean']:.3f} pessimistic {r['seg_corr_pessimistic']:.3f} | members agree "
                  f"{r['member_agreement']:.3f}", file=sys.stderr)
    gain = [r["corr_pessimistic"] - r["corr_mean"] for r in rows]
    emit({"bench": "reward_spread", "checkpoints": len(rows), "rows": rows,
          "pessimistic_minus_mean_corr": float(np.mean(gain))})


if __name__ == "__main__":
    main()
