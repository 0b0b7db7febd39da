"""Learner update throughput: our SAC+BC update against a plain single-file PyTorch SAC update.

Baseline ("plain SAC"): the way single-file implementations write it — two separate Q networks
with their own forward passes, one optimiser each for Q, actor and temperature, fp32, no BC term.
Ours: TrendLearner.update() — replay sampling, the alpha(t) demo share, SAC + lambda_BC * BC,
fused twin critics — in fp32 and with bf16 autocast. Same sizes: batch 512, 3x256 networks,
obs 39, action 4, replay of 100k transitions, one target update every 2 steps.

    python bench/learner.py --quick
"""

from __future__ import annotations

import argparse
import math
import time

import numpy as np
import torch
import torch.nn.functional as F
from _common import emit
from torch import nn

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


def time_plain(data, n: int, warmup: int) -> float:
    torch.manual_seed(0)
    sac = PlainSAC()
    rng = np.random.default_rng(0)
    size = len(data["obs"])

    def batch():
        i = rng.integers(0, size, BATCH)
        return [torch.as_tensor(data[k][i]) for k in ("obs", "act", "reward", "next_obs", "not_done")]

    for _ in range(warmup):
        sac.update(*batch())
    t = time.perf_counter()
    for _ in range(n):
        sac.update(*batch())
    return n / (time.perf_counter() - t)


def time_ours(data, n: int, warmup: int, bf16: bool) -> float:
    from trend_core.config import load_config
    from trend_core.demos import Demos
    from trend_core.learner import TrendLearner

    cfg = load_config(environ={}, overrides={"sac": {"bf16": bf16}, "train": {"device": "cpu"}})
    rng = np.random.default_rng(1)
    demo = Demos("button-press-v3", [rng.standard_normal((501, OBS)).astype(np.float32)],
                 [rng.uniform(-1, 1, (500, ACT)).astype(np.float32)], [np.zeros(500, np.float32)], [True], [0])
    lrn = TrendLearner(cfg, OBS, ACT, demo, torch.device("cpu"))
    size = len(data["obs"])
    lrn.replay.add_batch(data["obs"], data["act"], data["next_obs"], data["reward"], np.zeros(size, bool))
    lrn.env_steps, lrn.reward_rounds = 10_000, 1  # alpha(t) = 0.45: 230 demo rows per batch, BC on
    for _ in range(warmup):
        lrn.update()
    t = time.perf_counter()
    for _ in range(n):
        lrn.update()
    return n / (time.perf_counter() - t)


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__)
    p.add_argument("--quick", action="store_true")
    p.add_argument("--updates", type=int, default=500)
    p.add_argument("--threads", type=int, default=0, help="torch threads (default: torch's choice)")
    args = p.parse_args()
    if args.threads:
        torch.set_num_threads(args.threads)
    n, warm = (60, 10) if args.quick else (args.updates, 50)
    data = fill(100_000, np.random.default_rng(0))
    plain = time_plain(data, n, warm)
    ours32 = time_ours(data, n, warm, bf16=False)
    ours16 = time_ours(data, n, warm, bf16=True)
    print(f"plain SAC fp32: {plain:.1f} updates/s | ours SAC+BC fp32: {ours32:.1f} | ours SAC+BC bf16: {ours16:.1f}"
          f" ({torch.get_num_threads()} threads)")
    emit({"bench": "learner", "plain_updates_per_s": plain, "ours_fp32_updates_per_s": ours32,
          "ours_bf16_updates_per_s": ours16, "ratio_fp32": ours32 / plain, "ratio": ours16 / plain,
          "threads": torch.get_num_threads(), "updates": n})


if __name__ == "__main__":
    main()
