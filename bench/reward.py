"""Reward-training cost of tri-teaching: one epoch with the tri selector against the plain
ensemble epoch (PEBBLE: every model on every pair of its own minibatches, no selection).

Same data (Hammer-sized pairs: 2 x 50 steps of obs 39 + action 4), same models (3 x 3x256),
same seeds. Ours uses the default peer losses ("cached": each model's prediction from its own
last pass over a pair); "fresh" (peers run on every minibatch) is reported too, and so is
`reward.backprop_selected_only` (gradients through the selected pairs only; ``ratio_selected_only``
= its epoch over the default tri epoch).

Beside them, the roof: the members' forward matmuls of one minibatch (K batched products of
(128 pairs x 2 x 50 rows) through 43 -> 256 -> 256 -> 256 -> 1) timed alone in the same run, and the
tri epoch's arithmetic rate as a fraction of it (``"roof_fraction"``; forward and backward counted
as 3x the forward's multiply-adds). Near 1, an epoch costs what its matmuls cost: only fewer pair
visits make a round cheaper.

Also the round's query scoring: disagreement over the candidate pairs (10 per query) from a full
pool (100 episodes x 10 segments), with the ensemble run once per distinct segment (ours) against
once per candidate side (the per-pair baseline), the two interleaved.

    python bench/reward.py --quick
"""

from __future__ import annotations

import argparse
import time

import numpy as np
import torch
from _common import emit

from trend_core.config import RewardConfig, SelectionConfig
from trend_core.queries import SegmentPool, disagreement_scores, pair_disagreement, uniform_pairs
from trend_core.reward import RewardEnsemble
from trend_core.reward_training import PreferenceDataset, RewardTrainer
from trend_core.segments import Segment


def epoch_time(data: PreferenceDataset, epochs: int, method: str, peer_losses: str = "cached",
               bf16: bool = False, selected_only: bool = False) -> float:
    rc = RewardConfig(early_stop_acc=1.0, bf16=bf16, backprop_selected_only=selected_only)
    ens = RewardEnsemble(39, 4, 3, rc.hidden, rc.layers, seed=0)
    sel = SelectionConfig(method=method, peer_losses=peer_losses)
    tr = RewardTrainer(ens, rc, sel, torch.device("cpu"), seed=0)
    tr.train_epoch(data, 0)  # the first epoch fills the cache (and warms up the allocator)
    t = time.perf_counter()
    for e in range(1, epochs + 1):
        tr.train_epoch(data, e)
    return (time.perf_counter() - t) / epochs


def forward_flops(pairs: int, k: int = 3, seg: int = 50, d_in: int = 43, hidden: int = 256, layers: int = 3) -> float:
    """Multiply-adds x 2 of the K members' forward over ``pairs`` pairs (both segments, every step)."""
    per_row = d_in * hidden + (layers - 1) * hidden * hidden + hidden
    return 2.0 * k * pairs * 2 * seg * per_row


def matmul_roof(batch: int = 128, repeats: int = 5, k: int = 3) -> float:
    """FLOP/s of the forward's matmuls alone (one minibatch, the K members batched as the ensemble is):
    the median of ``repeats`` timings after a warm-up."""
    g = torch.Generator().manual_seed(0)
    x0 = torch.randn(k, batch * 2 * 50, 43, generator=g)
    ws = [torch.randn(k, a, b, generator=g) * 0.05 for a, b in ((43, 256), (256, 256), (256, 256), (256, 1))]

    def chain() -> torch.Tensor:
        x = x0
        for w in ws:
            x = torch.bmm(x, w)
        return x

    chain()
    ts = []
    for _ in range(repeats):
        t = time.perf_counter()
        chain()
        ts.append(time.perf_counter() - t)
    return forward_flops(batch, k) / float(np.median(ts))


def query_scoring_times(candidates: int, repeats: int) -> tuple[float, float, float]:
    """Median seconds to score ``candidates`` pairs per pair (baseline) and per segment (ours), and
    the largest difference between their scores."""
    rng = np.random.default_rng(1)
    pool = SegmentPool(100)
    for e in range(100):
        for _ in range(10):
            pool.add(Segment(obs=rng.standard_normal((51, 39)).astype(np.float32),
                             actions=rng.uniform(-1, 1, (50, 4)).astype(np.float32),
                             rewards=rng.random(50).astype(np.float32), successes=np.zeros(50, bool),
                             terminals=np.zeros(50, bool), episode=e))
    ens, cpu = RewardEnsemble(39, 4, 3, 256, 3, seed=0), torch.device("cpu")
    cand = uniform_pairs(pool.ids(), candidates, rng)

    def per_pair() -> np.ndarray:
        o0, a0 = pool.stack(cand[:, 0])
        o1, a1 = pool.stack(cand[:, 1])
        return disagreement_scores(ens, np.stack([o0, o1], 1), np.stack([a0, a1], 1), cpu)

    def per_segment() -> np.ndarray:
        return pair_disagreement(ens, pool, cand, cpu)

    diff = float(np.abs(per_pair() - per_segment()).max())  # (also the warm-up)
    base, ours = [], []
    for _ in range(repeats):
        for f, out in ((per_pair, base), (per_segment, ours), (per_segment, ours), (per_pair, base)):
            t = time.perf_counter()
            f()
            out.append(time.perf_counter() - t)
    return float(np.median(base)), float(np.median(ours)), diff


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__)
    p.add_argument("--quick", action="store_true")
    p.add_argument("--pairs", type=int, default=2000)
    p.add_argument("--epochs", type=int, default=3)
    p.add_argument("--bf16", action="store_true")
    p.add_argument("--threads", type=int, default=0, help="torch threads (0: torch's default)")
    args = p.parse_args()
    if args.threads < 0:
        p.error(f"--threads must be 0 (torch's default) or more, got {args.threads}")
    if args.threads:
        torch.set_num_threads(args.threads)
    pairs, epochs = (384, 2) if args.quick else (args.pairs, args.epochs)
    rng = np.random.default_rng(0)
    data = PreferenceDataset(39, 4, 50, pairs)
    data.add(rng.standard_normal((pairs, 2, 50, 39)).astype(np.float32),
             rng.uniform(-1, 1, (pairs, 2, 50, 4)).astype(np.float32), (rng.random(pairs) < 0.5).astype(np.float32))
    roof_before = matmul_roof()
    plain = epoch_time(data, epochs, method="none", bf16=args.bf16)
    tri = epoch_time(data, epochs, method="tri", bf16=args.bf16)
    roof = float(np.median([roof_before, matmul_roof()]))  # around the epochs: drift hits both alike
    tri_rate = 3 * forward_flops(pairs) / tri
    fresh = epoch_time(data, epochs, method="tri", peer_losses="fresh", bf16=args.bf16)
    sel_only = epoch_time(data, epochs, method="tri", bf16=args.bf16, selected_only=True)
    print(f"epoch over {pairs} pairs: plain ensemble {plain:.2f}s | tri (cached peers) {tri:.2f}s | "
          f"tri (fresh peers) {fresh:.2f}s | tri, backprop through the selected pairs only {sel_only:.2f}s "
          f"({sel_only / tri:.2f}x tri)")
    print(f"tri epoch {tri_rate / 1e9:.1f} GFLOP/s against {roof / 1e9:.1f} GFLOP/s for its forward's matmuls alone: "
          f"{tri_rate / roof:.2f} of the roof")
    candidates = 300 if args.quick else 1000
    q_base, q_ours, q_diff = query_scoring_times(candidates, 1 if args.quick else 3)
    print(f"query scoring, {candidates} candidate pairs: per pair {q_base:.2f}s | per segment {q_ours:.2f}s "
          f"(scores differ by at most {q_diff:.1e})")
    emit({"bench": "reward", "pairs": pairs, "plain_epoch_s": plain, "tri_epoch_s": tri, "tri_fresh_epoch_s": fresh,
          "ratio": tri / plain, "ratio_fresh": fresh / plain, "bf16": args.bf16,
          "tri_gflops": tri_rate / 1e9, "matmul_roof_gflops": roof / 1e9, "roof_fraction": tri_rate / roof,
          "tri_selected_only_epoch_s": sel_only, "ratio_selected_only": sel_only / tri,
          "query_candidates": candidates, "query_per_pair_s": q_base, "query_per_segment_s": q_ours,
          "query_scoring_ratio": q_ours / q_base, "query_scores_max_diff": q_diff,
          "threads": torch.get_num_threads()})


if __name__ == "__main__":
    main()
