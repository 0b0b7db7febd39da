"""The learner service keeps every segment that reaches it: a reward round falling due in the middle
of a batch taken off the inbox leaves the rest of the batch for the next pass, it does not drop it."""

from __future__ import annotations

import dataclasses
import socket

import numpy as np

from services.bus.codec import encode_segment
from services.bus.keys import Keys
from services.bus.session import open_session
from services.config import BusConfig, load_service_config
from services.learner.service import LearnerService
from tests.svc_helpers import wait_for, write_config
from trend_core.segments import Segment

SEG, N = 20, 12  # twelve 20-step segments at once; the first round is due after the 100 seed steps


def _port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _segment(rng: np.random.Generator, episode: int, t0: int) -> Segment:
    return Segment(obs=rng.uniform(-1, 1, (SEG + 1, 39)).astype(np.float32),
                   actions=rng.uniform(-1, 1, (SEG, 4)).astype(np.float32),
                   rewards=rng.random(SEG).astype(np.float32), successes=np.zeros(SEG, bool),
                   terminals=np.zeros(SEG, bool), actor="actor-0", episode=episode, t0=t0)


def test_segments_behind_a_due_round_in_one_batch_are_all_kept(tmp_path):
    endpoint = f"tcp/127.0.0.1:{_port()}"
    cfg = load_service_config(write_config(tmp_path / "c.toml", steps=10_000), environ={},
                              overrides={"bus": {"listen": [endpoint], "multicast_scouting": False},
                                         "train": {"device": "cpu"}})
    svc = LearnerService(cfg, tmp_path / "run")
    svc._open()  # the learner's real Zenoh session and inboxes, without its serving loop
    actor = open_session(BusConfig(connect=[endpoint]))
    try:
        svc.labellers.add("labeller-0")  # a round may open: a labeller is alive
        pub = actor.declare_publisher(Keys(cfg.run).segment("actor-0"))
        wait_for(lambda: pub.matching_status.matching, 30, "the learner's segment subscriber")
        rng = np.random.default_rng(0)
        for i in range(N):
            seg = _segment(rng, episode=i // 5, t0=(i % 5) * SEG)
            pub.put(encode_segment(seg, cfg.run, cfg.env.task, seq=i).SerializeToString())
        wait_for(lambda: len(svc.seg_inbox) == N, 30, "all segments in the learner's inbox")
        passes = 0
        while len(svc.seg_inbox) or svc.seg_backlog or svc.seg_ready:
            svc._drain_segments()  # stops at the due round each pass, as the serving loop's does
            passes += 1
            assert passes <= N
        assert passes > 1  # the round did interrupt the batch
        assert svc.learner.round_due()
        assert svc.received == {"actor-0": N * SEG} and svc.learner.env_steps == N * SEG
        assert len(svc.learner.replay) == N * SEG and svc.drops.total == 0
    finally:
        actor.close()
        svc._close()


def test_a_segment_whose_physics_is_not_finite_is_dropped_at_the_learner(tmp_path):
    # The learner forwards physics to the labeller unread; unchecked, a NaN in it made the labeller
    # drop the learner's whole query later, uncounted at the learner. Now it is dropped on arrival.
    from trend_core.envs import MetaWorldEnv
    from trend_core.segments import SegmentRecorder

    endpoint = f"tcp/127.0.0.1:{_port()}"
    cfg = load_service_config(write_config(tmp_path / "c.toml", steps=10_000), environ={},
                              overrides={"bus": {"listen": [endpoint], "multicast_scouting": False},
                                         "train": {"device": "cpu"}})
    env = MetaWorldEnv(cfg.env.task, seed=0, episode_length=100)
    rec, rng = SegmentRecorder(SEG), np.random.default_rng(0)
    rec.start(env.reset(), env)
    for _ in range(SEG):
        a = rng.uniform(-1, 1, 4).astype(np.float32)
        obs, r, s, _ = env.step(a)
        rec.record(a, obs, r, s, env)
    seg = rec.emit("actor-0", 0, 0)
    good = encode_segment(seg, cfg.run, cfg.env.task, seq=0)
    qpos = seg.physics.qpos.copy()
    qpos[3, 0] = np.nan
    bad = encode_segment(dataclasses.replace(seg, physics=dataclasses.replace(seg.physics, qpos=qpos)), cfg.run,
                         cfg.env.task, seq=1)
    svc = LearnerService(cfg, tmp_path / "run")
    svc._open()
    actor = open_session(BusConfig(connect=[endpoint]))
    try:
        pub = actor.declare_publisher(Keys(cfg.run).segment("actor-0"))
        wait_for(lambda: pub.matching_status.matching, 30, "the learner's segment subscriber")
        pub.put(bad.SerializeToString())
        pub.put(good.SerializeToString())
        wait_for(lambda: len(svc.seg_inbox) == 2, 30, "both segments in the learner's inbox")
        svc._drain_segments()
        assert svc.drops.snapshot() == {"segment:non_finite": 1}
        assert svc.received == {"actor-0": SEG} and len(svc.learner.replay) == SEG
    finally:
        actor.close()
        svc._close()
