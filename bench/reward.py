"""Reward-training cost of tri-teaching: one epoch with the tri selector against the plain
ensemble epoch (PEBBLE: every model on every pair of its own minibatches, no selection).

Same data (Hammer-sized pairs: 2 x 50 steps of obs 39 + action 4), same models (3 x 3x256),
same seeds. Ours uses the default peer losses ("cached": each model's prediction from its own
last pass over a pair); "fresh" (peers run on every minibatch) is reported too.

    python bench/reward.py --quick
"""

from __future__ import annotations

import argparse
import time

import numpy as np
import torch
from _common import emit

from trend_core.config import RewardConfig, SelectionConfig
from trend_core.reward import RewardEnsemble
from trend_core.reward_training import PreferenceDataset, RewardTrainer


def epoch_time(data: PreferenceDataset, epochs: int, method: str, peer_losses: str = "cached",
               bf16: bool = False) -> float:
    rc = RewardConfig(early_stop_acc=1.0, bf16=bf16)
    ens = RewardEnsemble(39, 4, 3, rc.hidden, rc.layers, seed=0)
    sel = SelectionConfig(method=method, peer_losses=peer_losses)
    tr = RewardTrainer(ens, rc, sel, torch.device("cpu"), seed=0)
    tr.train_epoch(data, 0)  # the first epoch fills the cache (and warms up the allocator)
    t = time.perf_counter()
    for e in range(1, epochs + 1):
        tr.train_epoch(data, e)
    return (time.perf_counter() - t) / epochs


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__)
    p.add_argument("--quick", action="store_true")
    p.add_argument("--pairs", type=int, default=2000)
    p.add_argument("--epochs", type=int, default=3)
    p.add_argument("--bf16", action="store_true")
    args = p.parse_args()
    pairs, epochs = (384, 2) if args.quick else (args.pairs, args.epochs)
    rng = np.random.default_rng(0)
    data = PreferenceDataset(39, 4, 50, pairs)
    data.add(rng.standard_normal((pairs, 2, 50, 39)).astype(np.float32),
             rng.uniform(-1, 1, (pairs, 2, 50, 4)).astype(np.float32), (rng.random(pairs) < 0.5).astype(np.float32))
    plain = epoch_time(data, epochs, method="none", bf16=args.bf16)
    tri = epoch_time(data, epochs, method="tri", bf16=args.bf16)
    fresh = epoch_time(data, epochs, method="tri", peer_losses="fresh", bf16=args.bf16)
    print(f"epoch over {pairs} pairs: plain ensemble {plain:.2f}s | tri (cached peers) {tri:.2f}s | "
          f"tri (fresh peers) {fresh:.2f}s")
    emit({"bench": "reward", "pairs": pairs, "plain_epoch_s": plain, "tri_epoch_s": tri, "tri_fresh_epoch_s": fresh,
          "ratio": tri / plain, "ratio_fresh": fresh / plain, "bf16": args.bf16})


if __name__ == "__main__":
    main()
