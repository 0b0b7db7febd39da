"""Actor throughput: env steps/s of the real actor service against the bare simulator loop.

Actor: `trend actor` as its own process, acting with a published policy (numpy forward pass),
recording physics state per step, encoding and publishing 50-step segments over Zenoh to this
process, with unlimited credits. Rate measured at the receiver from first to last segment.
Baseline: the bare simulator loop over the very same steps — the actor's env, same seed, the
actions it published replayed open loop (MuJoCo is deterministic, so the physics work is
identical; policy actions cost the simulator more contacts than random ones would).

    python bench/actor.py --quick
"""

from __future__ import annotations

import argparse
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
from services.bus.codec import DropCounter
from services.bus.keys import Keys
from services.bus.session import Inbox, open_session
from services.config import BusConfig
from trend_core.config import SACConfig
from trend_core.envs import MetaWorldEnv
from trend_core.sac import Actor


def bare_loop(task: str, seed: int, per_env: list[list[np.ndarray]]) -> float:
    """Env i (seed + 7919 i, as the actor seeds it) replays the actions env i took, the envs
    interleaved step by step as the actor steps them (same physics work, same cache behaviour)."""
    envs = [MetaWorldEnv(task, seed=seed + 7919 * i) for i in range(len(per_env))]
    for env in envs:
        env.reset()
    t = time.perf_counter()
    steps = 0
    for k in range(max(len(a) for a in per_env)):
        for env, actions in zip(envs, per_env, strict=True):
            if k < len(actions):
                _, _, _, done = env.step(actions[k])
                steps += 1
                if done:
                    env.reset()
    return steps / (time.perf_counter() - t)


def actor_rate(task: str, episodes: int, num_envs: int) -> tuple[float, int, list[list[np.ndarray]]]:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    ep = f"tcp/127.0.0.1:{port}"
    keys = Keys("bench")
    session = open_session(BusConfig(listen=[ep]))
    drops = DropCounter()
    inbox = Inbox(session, keys.segments, drops)
    cfg = SACConfig()
    actor = Actor(39, 4, cfg.hidden, cfg.layers, cfg.log_std_min, cfg.log_std_max)
    buf = io.BytesIO()
    torch.save(actor.state_dict(), buf)
    snap = pb.PolicySnapshot(run="bench", version=1, env_steps=0, weights=buf.getvalue(), task=task).SerializeToString()
    queryable = session.declare_queryable(keys.policy, lambda q: q.reply(keys.policy, snap))
    grant = pb.Control(run="bench", granted_steps={"a0": 10**12}, incarnation=1).SerializeToString()
    with tempfile.TemporaryDirectory() as tmp:
        conf = Path(tmp) / "c.toml"
        conf.write_text(f'run = "bench"\n[env]\ntask = "{task}"\n')
        env = {"TREND_BUS__CONNECT": json.dumps([ep]), "TREND_ACTOR__ID": "a0",
               "TREND_ACTOR__NUM_ENVS": str(num_envs)}
        proc = spawn_cli(["actor", "-c", str(conf), "--episodes", str(episodes)], env=env)
        times, steps, segs = [], 0, []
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
                steps += seg.actions.shape[0]
                segs.append(seg)
        for _, payload in inbox.drain():
            times.append(time.perf_counter())
            seg = pb.Segment()
            seg.ParseFromString(payload)
            steps += seg.actions.shape[0]
            segs.append(seg)
    queryable.undeclare()
    session.close()
    first_seg_steps = 50
    rate = (steps - first_seg_steps) / (times[-1] - times[0])
    segs.sort(key=lambda m: m.seq)
    # With unlimited credit the envs run in lockstep: env i plays episodes i, i + n, i + 2n, ...
    per_env: list[list[np.ndarray]] = [[] for _ in range(num_envs)]
    for m in segs:
        per_env[m.episode % num_envs].extend(np.frombuffer(m.actions.data, "<f4").reshape(-1, 4))
    return rate, steps, per_env


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__)
    p.add_argument("--quick", action="store_true")
    p.add_argument("--task", default="button-press-v3")
    p.add_argument("--episodes", type=int, default=10)
    p.add_argument("--repeats", type=int, default=3)
    p.add_argument("--num-envs", type=int, default=4, help="envs per actor (actor.num_envs)")
    args = p.parse_args()
    episodes = (2 if args.quick else args.episodes) * args.num_envs
    from services.config import actor_seed_offset

    rates, bases = [], []
    for _ in range(1 if args.quick else args.repeats):  # interleaved: machine drift hits both alike
        rate, steps, per_env = actor_rate(args.task, episodes, args.num_envs)
        rates.append(rate)
        bases.append(bare_loop(args.task, actor_seed_offset("a0", 0), per_env))  # the actor's seed (train.seed 0)
    rate, base = float(np.median(rates)), float(np.median(bases))
    print(f"bare simulator loop: {base:.0f} steps/s; actor service ({args.num_envs} envs, one batched policy "
          f"call a step): {rate:.0f} steps/s ({steps} steps published, physics recorded)")
    emit({"bench": "actor", "task": args.task, "bare_steps_per_s": base, "actor_steps_per_s": rate,
          "steps": steps, "repeats": len(rates), "num_envs": args.num_envs, "ratio": rate / base})


if __name__ == "__main__":
    main()
