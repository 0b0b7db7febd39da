"""Learner update throughput: our SAC+BC update against a plain single-file PyTorch SAC update.

Baseline ("plain SAC"): the way single-file implementations write it — two separate Q networks
with their own forward passes, one optimiser each for Q, actor and temperature, fp32, no BC term.
Ours: TrendLearner.update() — replay sampling, the alpha(t) demo share, SAC + lambda_BC * BC,
fused twin critics — in fp32 and with bf16 autocast, each eager and with its two loss graphs compiled
(sac.compile). "ratio" is the compiled update in the precision ``bf16 = "auto"`` picks on this device
(bf16 where it computes bf16 in hardware, fp32 elsewhere: the quickstart's setting), "ratio_eager"
the same precision eager.
Same sizes: batch 256 and 512, 3x256 networks, obs 39, action 4, replay of 100k transitions, one
target update every 2 steps.

Both are warmed up, then timed in alternating chunks; the figure is the median of the per-chunk
ratios with its range. The update's FLOPs (counted by torch) against what a back-to-back run of its
own matmul shapes achieves gives the fraction of this CPU's usable peak.

    python bench/learner.py --quick
    python bench/learner.py --device cuda          # on a GPU machine
"""

from __future__ import annotations

import argparse
import math
import time
from collections.abc import Callable

import numpy as np
import torch
import torch.nn.functional as F
from _common import emit
from torch import nn

from trend_core.kernels import use_bf16

OBS, ACT, HID, BATCH = 39, 4, 256, 512


# ---- the baseline, written as a single-file SAC usually is ------------------------------------
def q_net() -> nn.Module:
    return nn.Sequential(nn.Linear(OBS + ACT, HID), nn.ReLU(), nn.Linear(HID, HID), nn.ReLU(),
                         nn.Linear(HID, HID), nn.ReLU(), nn.Linear(HID, 1))


class PlainActor(nn.Module):
    def __init__(self):
        super().__init__()
        self.trunk = nn.Sequential(nn.Linear(OBS, HID), nn.ReLU(), nn.Linear(HID, HID), nn.ReLU(),
                                   nn.Linear(HID, HID), nn.ReLU())
        self.mean = nn.Linear(HID, ACT)
        self.log_std = nn.Linear(HID, ACT)

    def get_action(self, x):
        h = self.trunk(x)
        mean, log_std = self.mean(h), torch.tanh(self.log_std(h))
        log_std = -5 + 0.5 * 7 * (log_std + 1)
        std = log_std.exp()
        normal = torch.distributions.Normal(mean, std)
        x_t = normal.rsample()
        y_t = torch.tanh(x_t)
        log_prob = normal.log_prob(x_t) - torch.log(1 - y_t.pow(2) + 1e-6)
        return y_t, log_prob.sum(1, keepdim=True)


class PlainSAC:
    def __init__(self):
        self.actor = PlainActor()
        self.qf1, self.qf2, self.qf1_t, self.qf2_t = q_net(), q_net(), q_net(), q_net()
        self.qf1_t.load_state_dict(self.qf1.state_dict())
        self.qf2_t.load_state_dict(self.qf2.state_dict())
        self.q_opt = torch.optim.Adam(list(self.qf1.parameters()) + list(self.qf2.parameters()), lr=3e-4)
        self.a_opt = torch.optim.Adam(self.actor.parameters(), lr=3e-4)
        self.log_alpha = torch.tensor(math.log(0.1), requires_grad=True)
        self.alpha_opt = torch.optim.Adam([self.log_alpha], lr=1e-4)
        self.step = 0

    def update(self, obs, act, rew, next_obs, not_done):
        alpha = self.log_alpha.exp().item()
        with torch.no_grad():
            na, nlp = self.actor.get_action(next_obs)
            q1t = self.qf1_t(torch.cat([next_obs, na], 1))
            q2t = self.qf2_t(torch.cat([next_obs, na], 1))
            target = rew.flatten() + not_done.flatten() * 0.99 * (torch.min(q1t, q2t) - alpha * nlp).view(-1)
        q1 = self.qf1(torch.cat([obs, act], 1)).view(-1)
        q2 = self.qf2(torch.cat([obs, act], 1)).view(-1)
        q_loss = F.mse_loss(q1, target) + F.mse_loss(q2, target)
        self.q_opt.zero_grad()
        q_loss.backward()
        self.q_opt.step()
        pi, logp = self.actor.get_action(obs)
        q_pi = torch.min(self.qf1(torch.cat([obs, pi], 1)), self.qf2(torch.cat([obs, pi], 1)))
        a_loss = ((alpha * logp) - q_pi).mean()
        self.a_opt.zero_grad()
        a_loss.backward()
        self.a_opt.step()
        with torch.no_grad():
            _, logp = self.actor.get_action(obs)
        alpha_loss = (-self.log_alpha.exp() * (logp + (-ACT))).mean()
        self.alpha_opt.zero_grad()
        alpha_loss.backward()
        self.alpha_opt.step()
        if self.step % 2 == 0:
            for p, tp in zip(list(self.qf1.parameters()) + list(self.qf2.parameters()),
                             list(self.qf1_t.parameters()) + list(self.qf2_t.parameters()), strict=True):
                tp.data.copy_(0.005 * p.data + 0.995 * tp.data)
        self.step += 1


def fill(n: int, rng):
    return {"obs": rng.standard_normal((n, OBS)).astype(np.float32), "act": rng.uniform(-1, 1, (n, ACT)).astype(
        np.float32), "reward": rng.random(n).astype(np.float32), "next_obs": rng.standard_normal((n, OBS)).astype(
        np.float32), "not_done": np.ones(n, np.float32)}


def plain_stepper(data, batch: int, device: torch.device) -> Callable[[], None]:
    torch.manual_seed(0)
    sac = PlainSAC()
    for m in (sac.actor, sac.qf1, sac.qf2, sac.qf1_t, sac.qf2_t):
        m.to(device)
    rng = np.random.default_rng(0)
    size = len(data["obs"])

    def step() -> None:
        i = rng.integers(0, size, batch)
        sac.update(*[torch.as_tensor(data[k][i], device=device) for k in ("obs", "act", "reward", "next_obs",
                                                                           "not_done")])
    return step


def ours_stepper(data, batch: int, bf16: bool, device: torch.device, compile_: bool = False) -> Callable[[], None]:
    from trend_core.config import load_config
    from trend_core.demos import Demos
    from trend_core.learner import TrendLearner

    cfg = load_config(environ={}, overrides={"sac": {"bf16": bf16, "batch_size": batch, "compile": compile_},
                                             "train": {"device": str(device)}})
    rng = np.random.default_rng(1)
    demo = Demos("button-press-v3", [rng.standard_normal((501, OBS)).astype(np.float32)],
                 [rng.uniform(-1, 1, (500, ACT)).astype(np.float32)], [np.zeros(500, np.float32)], [True], [0])
    lrn = TrendLearner(cfg, OBS, ACT, demo, device)
    size = len(data["obs"])
    lrn.replay.add_batch(data["obs"], data["act"], data["next_obs"], data["reward"], np.zeros(size, bool))
    lrn.env_steps, lrn.reward_rounds = 10_000, 1  # alpha(t) = 0.45 of the batch from the demos, BC on
    return lrn.update


def sync(device: torch.device) -> None:
    if device.type == "cuda":
        torch.cuda.synchronize()


def interleaved(steppers: dict[str, Callable[[], None]], chunks: int, per_chunk: int, warmup: int,
                device: torch.device) -> dict[str, list[float]]:
    """Updates/s of each stepper in alternating chunks (the order rotates every chunk), after a
    warm-up of each: this machine's speed drifts by 3x within an hour, so only ratios taken from
    neighbouring chunks mean anything."""
    for f in steppers.values():
        for _ in range(warmup):
            f()
    sync(device)
    names = list(steppers)
    rates: dict[str, list[float]] = {n: [] for n in names}
    for c in range(chunks):
        for n in names[c % len(names):] + names[: c % len(names)]:
            t = time.perf_counter()
            for _ in range(per_chunk):
                steppers[n]()
            sync(device)
            rates[n].append(per_chunk / (time.perf_counter() - t))
    return rates


def update_flops(step: Callable[[], None]) -> int:
    """Floating-point operations of one update (forward, backward, optimiser), counted by torch."""
    from torch.utils.flop_counter import FlopCounterMode

    with FlopCounterMode(display=False) as fc:
        step()
    return int(fc.get_total_flops())


def matmul_peak(batch: int, bf16: bool, device: torch.device, reps: int = 200) -> float:
    """FLOP/s of the update's own matmul shapes run back to back (critic and actor layers, forward
    and both backward products): what this CPU gives these shapes, the roof the update is held to."""
    dt = torch.bfloat16 if bf16 else torch.float32
    shapes = [(batch, OBS + ACT, HID), (batch, HID, HID), (batch, HID, HID), (batch, HID, 1), (batch, OBS, HID),
              (batch, HID, 2 * ACT)]
    mats = [(torch.randn(m, k, dtype=dt, device=device), torch.randn(k, n, dtype=dt, device=device))
            for m, k, n in shapes]
    flops = sum(2 * m * k * n for m, k, n in shapes)
    for a, b in mats * 10:
        a @ b
    sync(device)
    t = time.perf_counter()
    for _ in range(reps):
        for a, b in mats:
            a @ b
    sync(device)
    return flops * reps / (time.perf_counter() - t)


def _stats(xs: list[float]) -> dict[str, float]:
    return {"median": float(np.median(xs)), "min": float(np.min(xs)), "max": float(np.max(xs))}


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__)
    p.add_argument("--quick", action="store_true", help="fewer, shorter chunks (same warm-up)")
    p.add_argument("--chunks", type=int, default=8, help="alternating chunks per batch size")
    p.add_argument("--per-chunk", type=int, default=60, help="updates per chunk")
    p.add_argument("--warmup", type=int, default=30, help="updates of each variant before timing")
    p.add_argument("--threads", type=int, default=2, help="torch threads (0: torch's choice)")
    p.add_argument("--device", default="cpu", help="cpu | cuda")
    args = p.parse_args()
    if args.threads:
        torch.set_num_threads(args.threads)
    device = torch.device(args.device)
    chunks, per_chunk = (3, 20) if args.quick else (args.chunks, args.per_chunk)
    data = fill(100_000, np.random.default_rng(0))
    out: dict[str, object] = {"bench": "learner", "device": str(device), "threads": torch.get_num_threads(),
                              "chunks": chunks, "per_chunk": per_chunk, "warmup": args.warmup}
    bf16 = use_bf16("auto", device)
    prec = "bf16" if bf16 else "fp32"
    out.update(precision=prec, bf16_native=bf16)
    for batch in (256, 512):
        steppers = {"plain": plain_stepper(data, batch, device)}
        for p_name, p_bf16 in (("fp32", False), ("bf16", True)):
            steppers[f"ours_{p_name}"] = ours_stepper(data, batch, p_bf16, device)
            steppers[f"ours_{p_name}_compiled"] = ours_stepper(data, batch, p_bf16, device, compile_=True)
        rates = interleaved(steppers, chunks, per_chunk, args.warmup, device)

        def over_plain(name: str, rates: dict[str, list[float]] = rates) -> dict[str, float]:
            return _stats([o / b for o, b in zip(rates[name], rates["plain"], strict=True)])

        flops = update_flops(steppers[f"ours_{prec}"])  # the compiled update does the same arithmetic
        peak = matmul_peak(batch, bf16, device)
        ups = float(np.median(rates[f"ours_{prec}_compiled"]))
        res = {"updates_per_s": {k: _stats(v) for k, v in rates.items()},
               "ratio": over_plain(f"ours_{prec}_compiled"), "ratio_eager": over_plain(f"ours_{prec}"),
               **{f"ratio_{k.removeprefix('ours_')}": over_plain(k) for k in steppers if k != "plain"},
               "update_gflop": flops / 1e9, "matmul_peak_gflops": peak / 1e9, "peak_fraction": ups * flops / peak}
        out[f"batch_{batch}"] = res
        r, med = res["ratio"], {k: v["median"] for k, v in res["updates_per_s"].items()}
        print(f"batch {batch}: plain {med['plain']:.1f} | ours fp32 {med['ours_fp32']:.1f}, compiled "
              f"{med['ours_fp32_compiled']:.1f} | bf16 {med['ours_bf16']:.1f}, compiled "
              f"{med['ours_bf16_compiled']:.1f} "
              f"updates/s; ratio ({prec}, compiled) {r['median']:.2f} [{r['min']:.2f}, {r['max']:.2f}], eager "
              f"{res['ratio_eager']['median']:.2f}; {flops / 1e9:.2f} GFLOP an update, "
              f"{100 * res['peak_fraction']:.0f}% of the {peak / 1e9:.0f} GFLOP/s its matmul shapes reach in {prec}")
    b512, b256 = out["batch_512"], out["batch_256"]
    out.update(ratio=b512["ratio"]["median"], ratio_256=b256["ratio"]["median"],  # type: ignore[index]
               peak_fraction=b512["peak_fraction"])  # type: ignore[index]
    emit(out)


if __name__ == "__main__":
    main()
