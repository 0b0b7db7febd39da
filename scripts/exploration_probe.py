"""Does the acting policy of a checkpoint ever reach the episodes it fails? Roll out its online actor,
sampled as it explores, with exploration noise of each colour given (sac.noise_beta: 0 white, 1 pink,
2 red), on episodes whose object starts at x >= --object-x-min (Button-Press: the buttons right of
centre, which a BC policy from one demo left of it misses), and print for each colour the success
rate, the median of the closest the hand came to the object's x, and the fraction that came within
2 cm. The same env episodes and seeds for every colour.

    .venv/bin/python scripts/exploration_probe.py RUN_DIR 20000 [--episodes 16] [--betas 0 1 2]
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from trend_core.config import TrendConfig  # noqa: E402
from trend_core.envs import make_env, task_spec  # noqa: E402
from trend_core.exploration import EpisodeNoise  # noqa: E402
from trend_core.learner import TrendLearner  # noqa: E402
from trend_core.runfolder import RunFolder, config_sections  # noqa: E402


def probe(lrn: TrendLearner, cfg: TrendConfig, beta: float, episodes: int, x_min: float, seed: int) -> dict:
    env = make_env(cfg.env, seed)
    noise = EpisodeNoise(beta, env.act_dim, env.max_steps, np.random.default_rng([seed, 23])) if beta else None
    torch.manual_seed(seed)
    rows = []
    while len(rows) < episodes:
        obs = env.reset()
        x = float(obs[4])
        if x < x_min:
            continue
        if noise is not None:
            noise.start()
        done, ok, gap = False, False, float("inf")
        while not done:
            obs, _r, s, done = env.step(lrn.act(obs, noise=None if noise is None else noise.next()))
            ok, gap = ok or s, min(gap, abs(float(obs[0]) - x))
        rows.append((float(ok), gap))
    r = np.array(rows)
    return {"beta": beta, "episodes": episodes, "success": float(r[:, 0].mean()),
            "hand_x_gap_median": float(np.median(r[:, 1])), "within_2cm": float((r[:, 1] < 0.02).mean())}


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("run_dir")
    p.add_argument("step", type=int, help="the checkpoint, by env step")
    p.add_argument("--episodes", type=int, default=16)
    p.add_argument("--betas", type=float, nargs="+", default=[0.0, 1.0, 2.0])
    p.add_argument("--object-x-min", type=float, default=0.03)
    p.add_argument("--seed", type=int, default=4321)
    args = p.parse_args()
    torch.set_num_threads(1)
    ck = RunFolder.load_checkpoint(Path(args.run_dir) / "checkpoints" / f"ckpt_{args.step:09d}.pt")
    cfg = TrendConfig.model_validate(config_sections(ck["config"], TrendConfig))
    spec = task_spec(cfg.env.task)
    lrn = TrendLearner(cfg, spec.obs_dim, spec.act_dim, None, torch.device("cpu"))
    lrn.load_state_dict(ck["learner"])
    for beta in args.betas:
        print(json.dumps({"env_steps": args.step, **probe(lrn, cfg, beta, args.episodes, args.object_x_min,
                                                          args.seed)}), flush=True)


if __name__ == "__main__":
    main()
