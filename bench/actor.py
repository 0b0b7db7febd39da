"""Actor throughput: env steps/s of the real actor service against the bare simulator loop.

Actor: `trend actor` as its own process, acting with a published policy (`actor.policy_kernel`:
the compiled kernel where it builds, else numpy), recording physics state per step, encoding and
publishing 50-step segments over Zenoh to this process, with unlimited credits. Rate measured at the
receiver from first to last segment.
Baseline: the bare simulator loop over the very same steps — the actor's env, same seed, the
actions it published replayed open loop (MuJoCo is deterministic, so the physics work is
identical; policy actions cost the simulator more contacts than random ones would).

    python bench/actor.py --quick
"""

from __future__ import annotations

import os

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")  # as `trend actor` runs (the policy floor's numpy calls)

import argparse
import contextlib
import io
import json
import socket
import tempfile
import time
from pathlib import Path

import numpy as np
import torch
from _common import emit, spawn_cli

from services.bus import trend_pb2 as pb
from services.bus.codec import DropCounter, decode_segment
from services.bus.keys import Keys
from services.bus.session import Inbox, open_session
from services.config import BusConfig
from trend_core.config import SACConfig
from trend_core.envs import MetaWorldEnv
from trend_core.native_policy import resolve as resolve_policy_kernel
from trend_core.sac import Actor, NumpyPolicy


def bare_loop(task: str, seed: int, per_env: list[list[np.ndarray]], policy=None) -> tuple[float, float]:
    """Steps/s and CPU seconds a step. Env i (seed + 7919 i, as the actor seeds it) replays the
    actions env i took, the envs interleaved step by step as the actor steps them (same physics
    work, same cache behaviour).
    With ``policy`` (a NumpyPolicy) the loop also makes the actor's batched policy call every step
    and discards its answer: the floor for any actor that acts with this network."""
    envs = [MetaWorldEnv(task, seed=seed + 7919 * i) for i in range(len(per_env))]
    obs = np.stack([env.reset() for env in envs])
    t, c = time.perf_counter(), time.process_time()
    steps = 0
    for k in range(max(len(a) for a in per_env)):
        if policy is not None:
            policy.sample(obs)
        for env, actions in zip(envs, per_env, strict=True):
            if k < len(actions):
                _, _, _, done = env.step(actions[k])
                steps += 1
                if done:
                    env.reset()
    return steps / (time.perf_counter() - t), (time.process_time() - c) / steps


def policy_call_us(policies: dict[str, NumpyPolicy], rows: int, calls: int, rounds: int = 5) -> dict[str, float]:
    """Thread CPU microseconds a ``sample`` call on ``rows`` observations, per policy: the median of
    ``rounds`` interleaved rounds (thread time: hardly moved by other processes taking the core)."""
    obs = np.random.default_rng(0).standard_normal((rows, 39)).astype(np.float32)
    times: dict[str, list[float]] = {name: [] for name in policies}
    for _ in range(rounds):
        for name, pol in policies.items():
            for _ in range(calls // 10):
                pol.sample(obs)
            t = time.thread_time()
            for _ in range(calls):
                pol.sample(obs)
            times[name].append((time.thread_time() - t) / calls * 1e6)
    return {name: float(np.median(v)) for name, v in times.items()}


def cpu_seconds(pid: int) -> float:
    """User + system CPU time of a live process, all its threads (Linux /proc)."""
    fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")


def policy_state() -> dict:
    """The weights the benchmark publishes (a fresh actor network, seeded)."""
    torch.manual_seed(0)
    cfg = SACConfig()
    return Actor(39, 4, cfg.hidden, cfg.layers, cfg.log_std_min, cfg.log_std_max).state_dict()


def actor_rate(task: str, episodes: int, num_envs: int,
               policy_kernel: str) -> tuple[float, float, int, list[list[np.ndarray]]]:
    """Steps/s at the receiver, the actor process's CPU seconds a step (between its first and last
    segment, so start-up is not counted), the steps and the actions each env took."""
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    ep = f"tcp/127.0.0.1:{port}"
    keys = Keys("bench")
    session = open_session(BusConfig(listen=[ep]))
    drops = DropCounter()
    inbox = Inbox(session, keys.segments, drops)
    buf = io.BytesIO()
    torch.save(policy_state(), buf)
    snap = pb.PolicySnapshot(run="bench", version=1, env_steps=0, weights=buf.getvalue(), task=task).SerializeToString()
    queryable = session.declare_queryable(keys.policy, lambda q: q.reply(keys.policy, snap))
    grant = pb.Control(run="bench", granted_steps={"a0": 10**12}, incarnation=1).SerializeToString()
    with tempfile.TemporaryDirectory() as tmp:
        conf = Path(tmp) / "c.toml"
        conf.write_text(f'run = "bench"\n[env]\ntask = "{task}"\n')
        env = {"TREND_BUS__CONNECT": json.dumps([ep]), "TREND_ACTOR__ID": "a0",
               "TREND_ACTOR__NUM_ENVS": str(num_envs), "TREND_ACTOR__POLICY_KERNEL": policy_kernel}
        proc = spawn_cli(["actor", "-c", str(conf), "--episodes", str(episodes)], env=env)
        times, steps, segs = [], 0, []
        cpu: list[tuple[int, float]] = []  # (steps received, actor CPU seconds) at each batch
        deadline = time.time() + 600
        last_grant = 0.0
        while proc.poll() is None and time.time() < deadline:
            if time.time() - last_grant > 0.05:  # as often as the learner sends credits, no more
                session.put(keys.control, grant)
                last_grant = time.time()
            item = inbox.get(timeout=0.05)
            batch = ([item] if item is not None else []) + inbox.drain()
            for _, payload in batch:
                seg = pb.Segment()
                seg.ParseFromString(payload)
                times.append(time.perf_counter())
                steps += seg.steps.length
                segs.append(seg)
            if batch:
                with contextlib.suppress(OSError, IndexError, ValueError):  # it just exited
                    cpu.append((steps, cpu_seconds(proc.pid)))
        for _, payload in inbox.drain():
            times.append(time.perf_counter())
            seg = pb.Segment()
            seg.ParseFromString(payload)
            steps += seg.steps.length
            segs.append(seg)
    queryable.undeclare()
    session.close()
    first_seg_steps = 50
    rate = (steps - first_seg_steps) / (times[-1] - times[0])
    (s0, c0), (s1, c1) = cpu[0], cpu[-1]
    cpu_per_step = (c1 - c0) / max(s1 - s0, 1)
    segs.sort(key=lambda m: m.seq)
    # With unlimited credit the envs run in lockstep: env i plays episodes i, i + n, i + 2n, ...
    per_env: list[list[np.ndarray]] = [[] for _ in range(num_envs)]
    for m in segs:
        per_env[m.episode % num_envs].extend(decode_segment(m, "bench", physics=False).actions)
    return rate, cpu_per_step, steps, per_env


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__)
    p.add_argument("--quick", action="store_true")
    p.add_argument("--task", default="button-press-v3")
    p.add_argument("--episodes", type=int, default=10)
    p.add_argument("--repeats", type=int, default=3)
    p.add_argument("--num-envs", type=int, default=4, help="envs per actor (actor.num_envs)")
    p.add_argument("--policy-kernel", default="auto", choices=["auto", "native", "numpy"],
                   help="the actor's policy forward pass (actor.policy_kernel)")
    args = p.parse_args()
    episodes = (2 if args.quick else args.episodes) * args.num_envs
    from services.config import actor_seed_offset

    cfg = SACConfig()
    kernel = resolve_policy_kernel(args.policy_kernel)  # what the actor process resolves it to
    policy = NumpyPolicy(policy_state(), cfg.log_std_min, cfg.log_std_max, kernel=kernel)
    numpy_policy = NumpyPolicy(policy_state(), cfg.log_std_min, cfg.log_std_max)
    rates, bases, floors, numpy_floors, cpu_ratios = [], [], [], [], []
    for _ in range(1 if args.quick else args.repeats):  # interleaved: machine drift hits both alike
        rate, cpu_actor, steps, per_env = actor_rate(args.task, episodes, args.num_envs, kernel)
        seed = actor_seed_offset("a0", 0)  # the actor's seed (train.seed 0)
        base, cpu_bare = bare_loop(args.task, seed, per_env)
        floors.append(bare_loop(args.task, seed, per_env, policy)[0])
        numpy_floors.append(bare_loop(args.task, seed, per_env, numpy_policy)[0] if kernel != "numpy"
                            else floors[-1])
        rates.append(rate)
        bases.append(base)
        cpu_ratios.append(cpu_bare / cpu_actor)
    call_us = policy_call_us({kernel: policy, "numpy": numpy_policy} if kernel != "numpy" else {"numpy": policy},
                             args.num_envs, 500 if args.quick else 3000)
    rate, base, floor = float(np.median(rates)), float(np.median(bases)), float(np.median(floors))
    numpy_floor = float(np.median(numpy_floors))
    cpu_ratio = float(np.median(cpu_ratios))
    # The CPU-time ratio (bare loop's CPU a step / the actor process's, all its threads) is a second
    # view that other load on the machine hardly moves; the wall-clock ratio is the figure.
    print(f"bare simulator loop: {base:.0f} steps/s; actor service ({args.num_envs} envs, one batched policy "
          f"call a step): {rate:.0f} steps/s ({steps} steps published, physics recorded); "
          f"CPU a step: ratio {cpu_ratio:.2f}; bare loop + the same policy calls: {floor:.0f} steps/s "
          f"({floor / base:.2f} of bare: acting with the network, before any bookkeeping; policy kernel "
          f"{kernel}; through numpy {numpy_floor:.0f} steps/s, {numpy_floor / base:.2f}); one policy call on "
          f"{args.num_envs} rows: " + ", ".join(f"{k} {v:.1f} us" for k, v in call_us.items()))
    emit({"bench": "actor", "task": args.task, "bare_steps_per_s": base, "actor_steps_per_s": rate,
          "steps": steps, "repeats": len(rates), "num_envs": args.num_envs, "ratio": rate / base,
          "ratios": [r / b for r, b in zip(rates, bases, strict=True)], "cpu_ratio": cpu_ratio,
          "bare_with_policy_steps_per_s": floor, "policy_floor_ratio": floor / base,
          "ratio_to_policy_floor": rate / floor, "policy_kernel": kernel,
          "bare_with_numpy_policy_steps_per_s": numpy_floor, "numpy_policy_floor_ratio": numpy_floor / base,
          "policy_call_us": call_us})


if __name__ == "__main__":
    main()
