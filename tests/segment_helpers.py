"""Random trajectory segments and labelled pairs for the learner's unit tests (shapes only; values
carry no task)."""

from __future__ import annotations

import numpy as np

from services.bus import trend_pb2 as pb
from services.bus.codec import BadMessage, SegmentHeader, parse
from trend_core.reward_training import PreferenceDataset
from trend_core.segments import Segment


def random_segment(rng: np.random.Generator, episode: int, h: int, obs_dim: int, act_dim: int) -> Segment:
    return Segment(obs=rng.normal(size=(h + 1, obs_dim)).astype(np.float32),
                   actions=rng.uniform(-1, 1, (h, act_dim)).astype(np.float32),
                   rewards=rng.normal(size=h).astype(np.float32), successes=np.zeros(h, bool),
                   terminals=np.zeros(h, bool), episode=episode)


def labelled_pairs(n: int, obs_dim: int, act_dim: int, h: int, seed: int = 0) -> PreferenceDataset:
    """n random pairs labelled (truthfully) by which segment has the larger sum of its first obs feature."""
    rng = np.random.default_rng(seed)
    d = PreferenceDataset(obs_dim, act_dim, h, n)
    obs = rng.normal(size=(n, 2, h, obs_dim)).astype(np.float32)
    act = rng.uniform(-1, 1, (n, 2, h, act_dim)).astype(np.float32)
    y = (obs[:, 1, :, 0].sum(1) > obs[:, 0, :, 0].sum(1)).astype(np.float32)
    d.add(obs, act, y, y)
    return d


def random_label_round(lrn, rng: np.random.Generator, h: int, obs_dim: int, act_dim: int) -> None:
    """One reward round of a TrendLearner on six random segments, its queries answered at random."""
    for e in range(6):
        lrn.add_segment(random_segment(rng, e, h, obs_dim, act_dim))
    queries = lrn.make_queries()
    lrn.add_labels({q.query_id: float(rng.integers(0, 2)) for q in queries})
    lrn.train_reward()


def same_decode_result(a: Segment | BadMessage, b: Segment | BadMessage) -> bool:
    """Two decode results (Segment or BadMessage) are the same result; ``b``'s arrays writable."""
    if isinstance(a, BadMessage) or isinstance(b, BadMessage):
        return type(a) is type(b) and (a.reason, str(a)) == (b.reason, str(b))
    arrays = ("obs", "actions", "rewards", "successes", "terminals")
    return (all(getattr(a, k).dtype == getattr(b, k).dtype and np.array_equal(getattr(a, k), getattr(b, k))
                and getattr(b, k).shape == getattr(a, k).shape and getattr(b, k).flags.writeable for k in arrays)
            and (a.actor, a.episode, a.t0, a.policy_version) == (b.actor, b.episode, b.t0, b.policy_version)
            and (a.physics is None) == (b.physics is None)
            and (a.physics is None or parse(pb.Physics, a.physics.serialized())
                 == parse(pb.Physics, b.physics.serialized())))


def same_message(m: pb.Segment | SegmentHeader, payload: bytes) -> bool:
    """``m`` (a parsed message, or the native scan's header) says what ``payload`` says."""
    want = parse(pb.Segment, payload)
    if isinstance(m, SegmentHeader):
        return m == SegmentHeader(want.run, want.actor, want.task, want.episode, want.t0, want.policy_version,
                                  want.seq, want.episode_end)
    return m.SerializeToString() == want.SerializeToString()
