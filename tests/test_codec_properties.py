"""Properties of the wire codecs, over inputs hypothesis makes up: whatever is well-formed round-trips
exactly, and whatever arrives — random arrays, flipped bits, cut-off bytes, NaN or inf anywhere —
either decodes to what its fields say or raises BadMessage, never anything else."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from hypothesis.extra import numpy as hnp

from services.bus import trend_pb2 as pb
from services.bus.codec import (
    ALLOWED_DTYPES,
    BadMessage,
    decode_array,
    decode_segment,
    decode_segments,
    encode_array,
    encode_segment,
    label_to_y,
    native_scan,
    parse,
)
from tests.segment_helpers import same_decode_result, same_message
from trend_core.segments import Segment, SegmentPhysics
from trend_core.teacher import NO_PREFERENCE

RUN, TASK = "r", "button-press-v3"
SETTINGS = settings(max_examples=150, deadline=None, suppress_health_check=[HealthCheck.too_slow])
small_shapes = hnp.array_shapes(min_dims=0, max_dims=3, min_side=0, max_side=5)


@st.composite
def arrays(draw) -> np.ndarray:
    dtype = np.dtype(draw(st.sampled_from(sorted(ALLOWED_DTYPES) + [">f4", ">f8", ">i4", ">i8"])))
    # Any finite value, the largest included: their squares overflow the decoder's one-dot-product
    # finiteness check, which must then check value by value and still let them through.
    elements = (st.floats(width=8 * dtype.itemsize, allow_nan=False, allow_infinity=False)
                if dtype.kind == "f" else None)
    return draw(hnp.arrays(dtype, draw(small_shapes), elements=elements))


@SETTINGS
@given(arrays())
def test_every_allowed_array_round_trips_exactly(a):
    msg = pb.Array()
    msg.ParseFromString(encode_array(a).SerializeToString())
    out = decode_array(msg, "a")
    assert out.dtype == a.dtype.newbyteorder("<") or out.dtype == a.dtype  # big-endian goes little
    assert out.shape == a.shape and np.array_equal(out, a)
    assert out.flags.writeable


@SETTINGS
@given(st.sampled_from(sorted(ALLOWED_DTYPES) + ["", "O", "<f2", ">f4", "<U8", "|V4", "x" * 50]),
       st.lists(st.integers(0, 2**32 - 1), max_size=5), st.binary(max_size=300),
       st.one_of(st.none(), st.lists(st.one_of(st.none(), st.integers(0, 6)), max_size=4).map(tuple)))
def test_any_array_message_decodes_to_what_it_says_or_raises_bad_message(dtype, shape, data, expect):
    msg = pb.Array(dtype=dtype, shape=shape, data=data)
    try:
        out = decode_array(msg, "a", shape=expect)
    except BadMessage:
        return
    assert out.dtype.str == dtype and out.shape == tuple(shape) and out.nbytes == len(data)
    if out.dtype.kind == "f" and out.size:
        assert np.isfinite(out).all()


@st.composite
def segments(draw, physics: bool | None = None) -> Segment:
    h, obs_dim, act_dim = draw(st.integers(1, 6)), draw(st.integers(1, 5)), draw(st.integers(1, 4))
    f32 = st.floats(-1e6, 1e6, width=32)
    obs = draw(hnp.arrays(np.float32, (h + 1, obs_dim), elements=f32))
    acts = draw(hnp.arrays(np.float32, (h, act_dim), elements=st.floats(-1, 1, width=32)))
    rewards = draw(hnp.arrays(np.float32, (h,), elements=f32))
    succ, term = (draw(hnp.arrays(np.bool_, (h,))) for _ in range(2))
    phys = None
    if physics if physics is not None else draw(st.booleans()):
        f64 = st.floats(-1e6, 1e6)
        nq, nm, nb = draw(st.integers(1, 4)), draw(st.integers(0, 2)), draw(st.integers(0, 3))
        phys = SegmentPhysics(*(draw(hnp.arrays(np.float64, s, elements=f64)) for s in
                                ((h + 1, nq), (h + 1, nq), (h + 1, nm, 3), (h + 1, nm, 4), (nb, 3), (nb, 3))))
    return Segment(obs, acts, rewards, succ, term, actor=draw(st.sampled_from(["a0", "actor-7"])),
                   episode=draw(st.integers(0, 2**40)), t0=draw(st.integers(0, 10_000)),
                   policy_version=draw(st.integers(0, 2**40)), physics=phys)


def _wire(seg: Segment) -> pb.Segment:
    return parse(pb.Segment, encode_segment(seg, RUN, TASK).SerializeToString())


@SETTINGS
@given(segments())
def test_every_well_formed_segment_round_trips_exactly(seg):
    m = _wire(seg)
    out = decode_segment(m, RUN, seg.obs.shape[1], seg.actions.shape[1], seg.length, TASK)
    for name in ("obs", "actions", "rewards", "successes", "terminals"):
        assert np.array_equal(getattr(out, name), getattr(seg, name)), name
    assert (out.actor, out.episode, out.t0, out.policy_version) == (seg.actor, seg.episode, seg.t0,
                                                                    seg.policy_version)
    assert (out.physics is None) == (seg.physics is None)
    if seg.physics is not None:
        for name in ("qpos", "qvel", "mocap_pos", "mocap_quat", "body_pos", "site_pos"):
            assert np.array_equal(getattr(out.physics, name), getattr(seg.physics, name)), name


FLOAT_BLOCKS = [("steps", "f32", "<f4"), ("physics", "f64", "<f8")]  # every float the segment carries


@SETTINGS
@given(segments(physics=True), st.sampled_from(FLOAT_BLOCKS), st.sampled_from([math.nan, math.inf, -math.inf]),
       st.integers(0, 10_000))
def test_a_non_finite_value_anywhere_is_refused(seg, block, bad, where):
    m = _wire(seg)
    sub, field, dtype = block
    holder = getattr(m, sub)
    a = np.frombuffer(getattr(holder, field), dtype=dtype).copy()
    a[where % a.size] = bad
    setattr(holder, field, a.tobytes())
    with pytest.raises(BadMessage) as e:
        decode_segment(parse(pb.Segment, m.SerializeToString()), RUN)
    assert e.value.reason == "non_finite"


@st.composite
def mangled(draw, payload: bytes) -> bytes:
    """Some bits flipped, then maybe cut short or lengthened with junk."""
    b = bytearray(payload)
    for pos in draw(st.lists(st.integers(0, len(b) * 8 - 1), min_size=1, max_size=8)):
        b[pos // 8] ^= 1 << (pos % 8)
    cut = draw(st.one_of(st.none(), st.integers(0, len(b))))
    return bytes(b[:cut] if cut is not None else b) + draw(st.binary(max_size=8))


_SEG = encode_segment(Segment(np.zeros((4, 3), np.float32), np.zeros((3, 2), np.float32), np.ones(3, np.float32),
                              np.zeros(3, bool), np.zeros(3, bool), actor="a0",
                              physics=SegmentPhysics(np.zeros((4, 2)), np.zeros((4, 2)), np.zeros((4, 1, 3)),
                                                     np.zeros((4, 1, 4)), np.zeros((2, 3)), np.zeros((1, 3)))),
                      RUN, TASK).SerializeToString()


@settings(max_examples=400, deadline=None)
@given(mangled(_SEG))
def test_damaged_segment_bytes_decode_or_raise_bad_message(payload):
    try:
        seg = decode_segment(parse(pb.Segment, payload), RUN, 3, 2, None, TASK)
    except BadMessage:
        return
    assert seg.obs.shape == (seg.length + 1, 3) and np.isfinite(seg.obs).all()
    assert np.abs(seg.actions).max(initial=0) <= 1 + 1e-6


@st.composite
def segment_batches(draw) -> tuple[list[bytes], int | None, int | None]:
    """A learner's drain: well-formed segments (several of one layout), some damaged, some carrying
    one NaN, an action out of range, a flag byte that is not 0 or 1, or finite values so large that
    a sum over them overflows (a batch check must not call them non-finite), in any order, and the
    dims the receiver expects (or None)."""
    first = draw(segments())
    pool = [first] + draw(st.lists(segments(), max_size=3))
    out = []
    for _ in range(draw(st.integers(1, 12))):
        seg = draw(st.sampled_from(pool))
        payload = encode_segment(seg, RUN, TASK, seq=len(out)).SerializeToString()
        kind = draw(st.sampled_from(["good", "good", "good", "mangled", "nan", "action", "flag", "huge"]))
        if kind == "mangled":
            payload = draw(mangled(payload))
        elif kind != "good":  # one field of the parsed message damaged, the rest as sent
            m = parse(pb.Segment, payload)
            if kind == "flag":
                flags = bytearray(m.steps.flags)
                flags[draw(st.integers(0, len(flags) - 1))] = draw(st.integers(2, 255))
                m.steps.flags = bytes(flags)
            else:
                a = np.frombuffer(m.steps.f32, np.float32).copy()
                n_obs = (seg.length + 1) * seg.obs.shape[1]
                if kind == "huge":
                    a[-seg.length:] = np.finfo(np.float32).max  # the rewards: finite, their sum is not
                else:
                    at = draw(st.integers(0, a.size - 1)) if kind == "nan" else n_obs + draw(
                        st.integers(0, seg.actions.size - 1))
                    a[at] = math.nan if kind == "nan" else 1.5
                m.steps.f32 = a.tobytes()
            payload = m.SerializeToString()
        out.append(payload)
    dims = draw(st.sampled_from([(None, None), (first.obs.shape[1], first.actions.shape[1])]))
    return out, *dims


# the Python decoder, and the compiled scan where it builds (each must give the one-by-one result)
NATIVE = [False, pytest.param(True, marks=pytest.mark.skipif(native_scan()[0] is None,
                                                             reason="no C compiler for the native segment scan"))]


@pytest.mark.parametrize("native", NATIVE, ids=["python", "native"])
@SETTINGS
@given(batch=segment_batches())
def test_a_batch_decodes_exactly_as_its_segments_do_one_by_one(native, batch):
    payloads, obs_dim, act_dim = batch
    got = decode_segments(payloads, RUN, obs_dim, act_dim, task=TASK, native=native)
    assert len(got) == len(payloads)
    for payload, (m, result) in zip(payloads, got, strict=True):
        try:
            want = decode_segment(parse(pb.Segment, payload), RUN, obs_dim, act_dim, task=TASK, physics=False)
        except BadMessage as e:
            want = e
        assert same_decode_result(want, result)
        if not isinstance(result, BadMessage):
            assert m is not None and same_message(m, payload)


@pytest.mark.parametrize("native", NATIVE, ids=["python", "native"])
def test_a_batch_with_one_bad_segment_still_delivers_the_others(native):
    rng = np.random.default_rng(0)
    segs = [Segment(rng.standard_normal((5, 3)).astype(np.float32), rng.uniform(-1, 1, (4, 2)).astype(np.float32),
                    np.ones(4, np.float32), np.zeros(4, bool), np.zeros(4, bool), actor=f"a{i}") for i in range(4)]
    payloads = [encode_segment(s, RUN, TASK).SerializeToString() for s in segs]
    m = parse(pb.Segment, payloads[2])
    a = np.frombuffer(m.steps.f32, np.float32).copy()
    a[0] = math.inf
    m.steps.f32 = a.tobytes()
    payloads[2] = m.SerializeToString()
    got = decode_segments(payloads, RUN, 3, 2, 4, TASK, native=native)
    assert [type(r).__name__ for _m, r in got] == ["Segment", "Segment", "BadMessage", "Segment"]
    assert got[2][1].reason == "non_finite"
    for k in (0, 1, 3):
        assert np.array_equal(got[k][1].obs, segs[k].obs) and got[k][1].actor == f"a{k}"


_LABEL = pb.PreferenceLabel(run=RUN, query_id=5, choice=pb.PreferenceLabel.SECOND, source="scripted",
                            seq=9).SerializeToString()


@settings(max_examples=300, deadline=None)
@given(mangled(_LABEL))
def test_damaged_label_bytes_give_a_known_preference_or_bad_message(payload):
    try:
        y = label_to_y(parse(pb.PreferenceLabel, payload))
    except BadMessage:
        return
    assert y in (0.0, 1.0, 0.5) or y == NO_PREFERENCE
