"""Codecs round-trip segments and labels, and reject bad arrays with a reason."""

import numpy as np
import pytest

from services.bus import trend_pb2 as pb
from services.bus.codec import (
    BadMessage,
    DropCounter,
    decode_array,
    decode_segment,
    encode_array,
    encode_segment,
    label_to_y,
    parse,
    y_to_choice,
)
from services.bus.keys import Keys
from trend_core.envs import MetaWorldEnv
from trend_core.segments import SegmentRecorder


def _real_segment():
    env = MetaWorldEnv("hammer-v3", seed=1, episode_length=30)
    rec = SegmentRecorder(10)
    obs = env.reset()
    rec.start(obs, env)
    rng = np.random.default_rng(0)
    for _ in range(10):
        a = rng.uniform(-1, 1, 4).astype(np.float32)
        obs, r, s, _ = env.step(a)
        rec.record(a, obs, r, s, env)
    return rec.emit("a0", 3, 7)


def test_segment_round_trips_with_physics():
    seg = _real_segment()
    wire = encode_segment(seg, "run1", "hammer-v3", seq=5).SerializeToString()
    back = decode_segment(parse(pb.Segment, wire), "run1", 39, 4, 10, task="hammer-v3")
    for f in ("obs", "actions", "rewards", "successes"):
        np.testing.assert_array_equal(getattr(back, f), getattr(seg, f))
    np.testing.assert_array_equal(back.physics.qpos, seg.physics.qpos)
    np.testing.assert_array_equal(back.physics.body_pos, seg.physics.body_pos)
    assert (back.actor, back.episode, back.policy_version) == ("a0", 3, 7)


def test_opaque_physics_is_forwarded_byte_for_byte():
    seg = _real_segment()
    m = encode_segment(seg, "r", "hammer-v3")
    light = decode_segment(m, "r", physics=False)
    again = encode_segment(light, "r", "hammer-v3")
    assert again.physics.SerializeToString() == m.physics.SerializeToString()


@pytest.mark.parametrize("mutate,reason", [
    (lambda a: setattr(a, "dtype", ">f4"), "bad_dtype"),
    (lambda a: setattr(a, "data", a.data[:-1]), "bad_size"),
    (lambda a: a.shape.__setitem__(0, 3), "bad_size"),
])
def test_bad_arrays_are_rejected_with_a_reason(mutate, reason):
    a = encode_array(np.zeros((4, 3), np.float32))
    mutate(a)
    with pytest.raises(BadMessage) as e:
        decode_array(a, "x", "<f4", (4, 3))
    assert e.value.reason == reason


def test_nan_and_inf_are_rejected():
    for bad in (np.nan, np.inf):
        a = np.zeros(5, np.float32)
        a[2] = bad
        with pytest.raises(BadMessage, match="non_finite"):
            decode_array(encode_array(a), "x")


def test_labels_map_both_ways():
    for y in (0.0, 1.0, 0.5, -1.0):
        assert label_to_y(pb.PreferenceLabel(choice=y_to_choice(y))) == y
    with pytest.raises(BadMessage):
        label_to_y(pb.PreferenceLabel(choice=0))


def test_garbage_bytes_are_undecodable_and_counted():
    drops = DropCounter()
    with pytest.raises(BadMessage) as e:
        parse(pb.Segment, b"\xff\xff\xff garbage")
    drops.add(e.value.reason)
    assert drops.snapshot() == {"undecodable": 1}


def test_key_expressions_reject_unsafe_ids():
    k = Keys("exp1")
    assert k.segment("actor-0") == "trend/exp1/segment/actor-0"
    assert k.parse_alive(k.alive("explore", "actor-3")) == ("explore", "actor-3")
    for bad in ("a/b", "*", "", "x" * 65):
        with pytest.raises(ValueError):
            k.segment(bad)


def test_a_segment_with_opaque_physics_survives_a_checkpoint_pickle():
    import io

    import torch

    seg = _real_segment()
    m = encode_segment(seg, "r", "hammer-v3")
    light = decode_segment(m, "r", physics=False)
    buf = io.BytesIO()
    torch.save({"pool": [light]}, buf)  # what the learner's checkpoint does with its segment pool
    back = torch.load(io.BytesIO(buf.getvalue()), weights_only=False)["pool"][0]
    assert encode_segment(back, "r", "hammer-v3").physics.SerializeToString() == m.physics.SerializeToString()


def test_counts_beyond_two_to_the_53_are_damaged_messages():
    # A query id or step count that SQLite's signed 64-bit INTEGER and float metric steps cannot hold
    # exactly is dropped as out_of_range instead of crashing the labeller's store or the metrics sinks
    # (both happened under bench/fuzz.py before this check).
    from services.bus.codec import MAX_COUNT, MAX_ID, BadMessage, check_count

    assert check_count(MAX_COUNT, "steps") == MAX_COUNT
    live_query_id = (1_797_320_000_000 << 20) + 5  # what a learner started today numbers its queries
    assert check_count(live_query_id, "query id", MAX_ID) == live_query_id
    with pytest.raises(BadMessage):
        check_count(2**63, "query id", MAX_ID)
    for bad in (MAX_COUNT + 1, 2**63, 2**64 - 1):
        with pytest.raises(BadMessage) as e:
            check_count(bad, "id")
        assert e.value.reason == "out_of_range"


def test_opaque_physics_is_still_checked_on_arrival():
    seg = _real_segment()
    m = encode_segment(seg, "r", "hammer-v3")
    f64 = np.frombuffer(m.physics.f64, "<f8").copy()
    f64[seg.physics.qpos.size] = np.inf  # qvel's first value: qvel follows qpos in the block
    m.physics.f64 = f64.tobytes()
    with pytest.raises(BadMessage, match="non_finite"):
        decode_segment(m, "r", physics=False)
    m.physics.nv += 1  # sizes that do not match the block
    with pytest.raises(BadMessage) as e:
        decode_segment(m, "r", physics=False)
    assert e.value.reason == "bad_size"


def test_segments_in_the_earlier_one_array_per_field_layout_still_decode():
    # Old label stores, old checkpoints' forwarded physics and older actors hold this layout.
    from services.bus.codec import encode_segment_arrays

    seg = _real_segment()
    old = parse(pb.Segment, encode_segment_arrays(seg, "r", "hammer-v3", seq=2).SerializeToString())
    assert not old.HasField("steps") and old.HasField("actions")
    back = decode_segment(old, "r", 39, 4, 10, task="hammer-v3")
    for f in ("obs", "actions", "rewards", "successes", "terminals"):
        np.testing.assert_array_equal(getattr(back, f), getattr(seg, f))
    for f in ("qpos", "qvel", "mocap_pos", "mocap_quat", "body_pos", "site_pos"):
        np.testing.assert_array_equal(getattr(back.physics, f), getattr(seg.physics, f))
    # forwarded unread by the learner, the old physics still reaches a labeller that can render it
    light = decode_segment(old, "r", physics=False)
    fwd = parse(pb.Segment, encode_segment(light, "r", "hammer-v3").SerializeToString())
    np.testing.assert_array_equal(decode_segment(fwd, "r").physics.qpos, seg.physics.qpos)
    old.physics.qvel.dtype = "<f4"
    with pytest.raises(BadMessage) as e:
        decode_segment(old, "r", physics=False)
    assert e.value.reason == "bad_dtype"


def _poke(block: bytes, at: int, value: int) -> bytes:
    b = bytearray(block)
    b[at] = value
    return bytes(b)


@pytest.mark.parametrize("mutate,reason", [
    (lambda m: setattr(m.steps, "f32", m.steps.f32[:-4]), "bad_size"),
    (lambda m: setattr(m.steps, "length", 9), "bad_shape"),  # 10 steps expected
    (lambda m: setattr(m.steps, "obs_dim", 38), "bad_shape"),
    (lambda m: setattr(m.steps, "length", 2**32 - 1), "bad_shape"),
    (lambda m: setattr(m.steps, "flags", _poke(m.steps.flags, 3, 2)), "bad_value"),
    (lambda m: setattr(m.steps, "flags", m.steps.flags + b"\x00"), "bad_size"),
    (lambda m: m.ClearField("steps"), "missing_field"),
    (lambda m: setattr(m.physics, "nbody", 2**31), "too_large"),
    (lambda m: setattr(m.physics, "nq", 0), "bad_shape"),
])
def test_bad_packed_segments_are_rejected_with_a_reason(mutate, reason):
    m = encode_segment(_real_segment(), "r", "hammer-v3")
    mutate(m)
    with pytest.raises(BadMessage) as e:
        decode_segment(parse(pb.Segment, m.SerializeToString()), "r", 39, 4, 10)
    assert e.value.reason == reason


def test_decoded_arrays_are_writable_copies_independent_of_the_message():
    m = encode_segment(_real_segment(), "r", "hammer-v3")
    seg = decode_segment(m, "r")
    seg.obs[0, 0] = 123.0
    seg.physics.qpos[0, 0] = 5.0
    again = decode_segment(m, "r")
    assert again.obs[0, 0] != 123.0 and again.physics.qpos[0, 0] != 5.0


def test_a_stored_segments_true_return_reads_either_layout():
    from services.bus.codec import encode_segment_arrays, true_return

    seg = _real_segment()
    for m in (encode_segment(seg, "r", "hammer-v3"), encode_segment_arrays(seg, "r", "hammer-v3")):
        back = parse(pb.Segment, m.SerializeToString())
        assert true_return(back) == pytest.approx(float(seg.rewards.sum()), rel=1e-6)
