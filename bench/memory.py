"""Learner memory with 1M stored transitions: ``ratio`` = GB of resident memory (goal <= 1.0).

Builds the learner with the default config (replay capacity 1M, 3 reward models, SAC), then
fills the replay buffer to 1M transitions, the segment pool to its 100-episode limit (1000
segments with physics state, as the learner service keeps them) and the preference dataset to
the full feedback budget (20,000 labelled pairs). Reports RSS before and after, in a fresh
process so nothing else is counted.

    python bench/memory.py --quick
"""

from __future__ import annotations

import argparse
import resource

import numpy as np
from _common import emit


def rss_gb() -> float:
    with open("/proc/self/status") as f:
        for line in f:
            if line.startswith("VmRSS:"):
                return int(line.split()[1]) / 1024**2
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024**2


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__)
    p.add_argument("--quick", action="store_true", help="same figure; the fill is already fast")
    p.add_argument("--transitions", type=int, default=1_000_000)
    args = p.parse_args()
    import torch

    from services.bus.codec import RawPhysics, encode_segment
    from trend_core.config import load_config
    from trend_core.learner import TrendLearner
    from trend_core.segments import Segment, SegmentPhysics

    cfg = load_config(environ={}, overrides={"train": {"device": "cpu"}})
    base = rss_gb()
    lrn = TrendLearner(cfg, 39, 4, None, torch.device("cpu"))
    after_init = rss_gb()
    rng = np.random.default_rng(0)
    n, chunk = args.transitions, 100_000
    for s in range(0, n, chunk):
        m = min(chunk, n - s)
        obs = rng.standard_normal((m, 39), dtype=np.float32)
        lrn.replay.add_batch(obs, rng.uniform(-1, 1, (m, 4)).astype(np.float32), obs, np.zeros(m, np.float32),
                             np.zeros(m, bool))
    h = cfg.reward.segment_length
    phys = SegmentPhysics(qpos=rng.standard_normal((h + 1, 17)), qvel=rng.standard_normal((h + 1, 16)),
                          mocap_pos=rng.standard_normal((h + 1, 1, 3)), mocap_quat=rng.standard_normal((h + 1, 1, 4)),
                          body_pos=rng.standard_normal((40, 3)), site_pos=rng.standard_normal((12, 3)))
    for e in range(cfg.query.pool_episodes):
        for t in range(10):
            seg = Segment(obs=rng.standard_normal((h + 1, 39), dtype=np.float32),
                          actions=rng.uniform(-1, 1, (h, 4)).astype(np.float32), rewards=np.zeros(h, np.float32),
                          successes=np.zeros(h, bool), terminals=np.zeros(h, bool), actor="a", episode=e, t0=50 * t)
            seg.physics = RawPhysics(encode_segment(Segment(**{**seg.__dict__, "physics": phys}), "r", "x")
                                     .physics.SerializeToString())
            lrn.pool.add(seg)
    k = cfg.query.budget
    lrn.prefs.add(rng.standard_normal((k, 2, h, 39), dtype=np.float32),
                  rng.uniform(-1, 1, (k, 2, h, 4)).astype(np.float32), np.zeros(k, np.float32))
    full = rss_gb()
    print(f"RSS: {base:.2f} GB at start, {after_init:.2f} GB with the learner built, {full:.2f} GB with "
          f"{len(lrn.replay):,} transitions, {len(lrn.pool)} pooled segments and {len(lrn.prefs):,} labelled pairs")
    emit({"bench": "memory", "transitions": len(lrn.replay), "pool_segments": len(lrn.pool),
          "labelled_pairs": len(lrn.prefs), "rss_start_gb": base, "rss_learner_gb": after_init, "rss_full_gb": full,
          "ratio": full})


if __name__ == "__main__":
    main()
