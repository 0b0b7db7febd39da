"""The compiled segment scan (`services/bus/native/segment_scan.c`) against the Python decoder, on wire
bytes written by hand: whatever protobuf allows and our senders never write (fields in another order,
padded varints, repeated or unknown fields, other wire types, values too wide for their field, bad
UTF-8, the earlier layout) must come out of ``decode_segments(native=True)`` exactly as one-by-one
Python decoding gives it, and the form our senders write must be taken by the scan itself."""

from __future__ import annotations

import pickle
import struct

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from services.bus import codec
from services.bus import trend_pb2 as pb
from services.bus.codec import (
    BadMessage,
    RawPhysics,
    SegmentHeader,
    decode_segment,
    decode_segments,
    encode_segment,
    native_scan,
    parse,
    resolve_segment_check,
)
from tests.native_helpers import start_without_compiler
from tests.segment_helpers import same_decode_result, same_message
from trend_core.config import ConfigError
from trend_core.segments import Segment, SegmentPhysics

pytestmark = pytest.mark.skipif(native_scan()[0] is None, reason="no C compiler for the native segment scan")
RUN, TASK = "r", "button-press-v3"


# ---- a protobuf writer of our own, so that a message can say what our encoder never would ------
def varint(v: int, pad: int = 0) -> bytes:
    out = bytearray()
    while True:
        b, v = v & 0x7F, v >> 7
        if v == 0 and pad == 0:
            out.append(b)
            return bytes(out)
        out.append(b | 0x80)
        if v == 0:
            pad -= 1
            if pad == 0:
                out.append(0)
                return bytes(out)


def key(num: int, wire_type: int) -> bytes:
    return varint(num << 3 | wire_type)


def vfield(num: int, v: int, pad: int = 0) -> bytes:
    return key(num, 0) + varint(v, pad)


def bfield(num: int, data: bytes) -> bytes:
    return key(num, 2) + varint(len(data)) + data


def fields(h: int = 3, od: int = 2, ad: int = 2, physics: bool = True, actor: bytes = b"a0") -> dict:
    """A segment as {name: (field number, encoded field)}, sub-messages as lists of encoded fields."""
    rng = np.random.default_rng(h * 100 + od * 10 + ad)
    f32 = np.concatenate([rng.standard_normal((h + 1) * od), rng.uniform(-1, 1, h * ad),
                          rng.standard_normal(h)]).astype("<f4").tobytes()
    flags = bytes(rng.integers(0, 2, 2 * h, dtype=np.uint8))
    steps = [vfield(1, h), vfield(2, od), vfield(3, ad), bfield(4, f32), bfield(5, flags)]
    out = {"run": bfield(1, RUN.encode()), "actor": bfield(2, actor), "episode": vfield(3, 7), "t0": vfield(4, 150),
           "version": vfield(5, 3), "task": bfield(6, TASK.encode()), "end": vfield(13, 1), "seq": vfield(14, 42),
           "steps": steps}
    if physics:
        nq, nv, nm, nb, ns = 2, 2, 1, 1, 1
        f64 = rng.standard_normal((h + 1) * (nq + nv + 7 * nm) + 3 * (nb + ns)).astype("<f8").tobytes()
        out["physics"] = [vfield(7, nq), vfield(8, nv), vfield(9, nm), vfield(10, nb), vfield(11, ns), bfield(12, f64)]
    return out


def assemble(f: dict, order: list[str] | None = None) -> bytes:
    parts = []
    for name in order or list(f):
        v = f[name]
        if name == "steps":
            parts.append(bfield(15, b"".join(v)))
        elif name == "physics":
            parts.append(bfield(12, b"".join(v)))
        else:
            parts.append(v)
    return b"".join(parts)


def judged_alike(payload: bytes, obs_dim=None, act_dim=None, seg_len=None, task=TASK):
    """decode_segments(native=True) on ``payload`` gives the one-by-one Python result; returns its message."""
    [(m, got)] = decode_segments([payload], RUN, obs_dim, act_dim, seg_len, task, native=True)
    try:
        want = decode_segment(parse(pb.Segment, payload), RUN, obs_dim, act_dim, seg_len, task, physics=False)
    except BadMessage as e:
        want = e
    assert same_decode_result(want, got), (want, got)
    if not isinstance(got, BadMessage):
        assert same_message(m, payload)
    return m, got


# ---- what the scan takes itself -----------------------------------------------------------------
def test_what_our_encoder_writes_is_taken_by_the_scan_and_decodes_exactly():
    rng = np.random.default_rng(1)
    segs = [Segment(rng.standard_normal((6, 4)).astype(np.float32), rng.uniform(-1, 1, (5, 3)).astype(np.float32),
                    rng.standard_normal(5).astype(np.float32), rng.random(5) < 0.5, rng.random(5) < 0.5,
                    actor=f"actor-{i}", episode=2**40 + i, t0=5 * i, policy_version=2**63 + i,
                    physics=SegmentPhysics(rng.standard_normal((6, 2)), rng.standard_normal((6, 2)),
                                           rng.standard_normal((6, 1, 3)), rng.standard_normal((6, 1, 4)),
                                           rng.standard_normal((3, 3)), rng.standard_normal((2, 3))))
            for i in range(5)]
    payloads = [encode_segment(s, RUN, TASK, seq=2**64 - 1 - i, episode_end=i % 2 == 1).SerializeToString()
                for i, s in enumerate(segs)]
    got = decode_segments(payloads, RUN, 4, 3, 5, TASK, native=True)
    for i, (seg, payload, (m, out)) in enumerate(zip(segs, payloads, got, strict=True)):
        assert isinstance(m, SegmentHeader), "the scan passed a well-formed segment to Python"
        assert m == SegmentHeader(RUN, f"actor-{i}", TASK, 2**40 + i, 5 * i, 2**63 + i, 2**64 - 1 - i, i % 2 == 1)
        for k in ("obs", "actions", "rewards", "successes", "terminals"):
            assert np.array_equal(getattr(out, k), getattr(seg, k)) and getattr(out, k).flags.writeable, k
        assert isinstance(out.physics, RawPhysics)
        assert parse(pb.Physics, out.physics.serialized()) == parse(pb.Segment, payload).physics
    # the arrays are the scan's own copy: writing one changes nothing else
    got[0][1].obs[0, 0] = 1e9
    assert got[1][1].obs[0, 0] == segs[1].obs[0, 0] and np.array_equal(got[0][1].actions, segs[0].actions)


def test_forwarded_physics_survives_a_checkpoint_and_a_re_encoding():
    payload = assemble(fields())
    [(_m, seg)] = decode_segments([payload], RUN, native=True)
    assert isinstance(seg.physics.payload, memoryview)  # a view into the payload, not a copy
    restored = pickle.loads(pickle.dumps(seg.physics))
    assert isinstance(restored.payload, bytes) and restored.payload == seg.physics.serialized()
    again = parse(pb.Segment, encode_segment(seg, RUN, TASK).SerializeToString())
    assert again.physics == parse(pb.Segment, payload).physics


def test_the_action_bound_is_the_python_checks_to_the_last_bit():
    # 1 + 2^-20 is the largest float32 not above 1 + 1e-6: taken; the next float32 up is refused
    edge = np.float32(1 + 2**-20)
    for a, ok in ((edge, True), (np.nextafter(edge, np.float32(2)), False), (-edge, True)):
        f = fields(h=1, od=1, ad=1, physics=False)
        f32 = bytearray(f["steps"][3][2:])
        struct.pack_into("<f", f32, 4 * 2, a)  # obs (2 values), then the one action
        f["steps"][3] = bfield(4, bytes(f32))
        m, got = judged_alike(assemble(f))
        assert isinstance(got, Segment) is ok and isinstance(m, SegmentHeader) is ok


# ---- what the scan leaves to Python -------------------------------------------------------------
MUTATIONS = ["shuffle", "pad", "repeat", "repeat_steps", "drop", "unknown", "unknown_steps", "old_layout",
             "old_physics", "wire_type", "wide_t0", "end_2", "bad_utf8", "empty_actor", "empty_steps", "cut",
             "wrong_run", "fixed32", "big_h", "flag_2", "nan_f64", "no_physics_sizes"]
BENIGN = {"shuffle", "pad"}  # protobuf reads them as the plain message: the scan must take them too


@settings(max_examples=400, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(st.lists(st.sampled_from(MUTATIONS), min_size=0, max_size=3), st.randoms(use_true_random=False),
       st.sampled_from([(None, None, None), (2, 2, 3), (2, 2, None), (3, 2, None)]))
def test_any_variant_of_the_wire_form_is_judged_as_python_judges_it(mutations, rnd, dims):
    f = fields()
    order = list(f)
    for mu in sorted(mutations, key=lambda mu: mu in ("empty_steps", "no_physics_sizes")):  # these two remove fields
        if mu == "shuffle":
            rnd.shuffle(order)
        elif mu == "pad":  # a non-canonical varint: same value, more bytes
            f["t0"] = vfield(4, 150, pad=rnd.randint(1, 3))
            f["steps"][0] = vfield(1, 3, pad=1)
        elif mu == "repeat":
            name = rnd.choice(["run", "actor", "episode", "seq", "task"])
            f[name] = f[name] + f[name]
        elif mu == "repeat_steps":
            f["steps"].append(f["steps"][rnd.randrange(len(f["steps"]))])
        elif mu == "drop":
            victim = rnd.choice([k for k in order if k != "run"])
            order.remove(victim)
        elif mu == "unknown":
            f["seq"] += rnd.choice([vfield(20, 1), bfield(31, b"xyz"), vfield(2**28, 5)])
        elif mu == "unknown_steps":
            f["steps"].append(vfield(9, 1))
        elif mu == "old_layout":
            f["seq"] += bfield(8, pb.Array(dtype="<f4", shape=[3, 2], data=bytes(24)).SerializeToString())
        elif mu == "old_physics" and "physics" in f:
            f["physics"].append(bfield(1, pb.Array(dtype="<f8", shape=[4, 2], data=bytes(64)).SerializeToString()))
        elif mu == "wire_type":
            f["episode"] = bfield(3, b"\x07")
        elif mu == "fixed32":
            f["t0"] = key(4, 5) + struct.pack("<I", 150)
        elif mu == "wide_t0":  # past 32 bits: protobuf keeps the low ones; the scan leaves it to protobuf
            f["t0"] = vfield(4, 2**32 + 150)
        elif mu == "end_2":
            f["end"] = vfield(13, 2)
        elif mu == "bad_utf8":
            f["actor"] = bfield(2, rnd.choice([b"\xed\xa0\x80", b"\xc0\xaf", b"a\xff", b"\xf8\x88\x80\x80\x80"]))
        elif mu == "empty_actor":
            f["actor"] = bfield(2, b"")
        elif mu == "empty_steps":
            f["steps"] = []
        elif mu == "wrong_run":
            f["run"] = bfield(1, b"other")
        elif mu == "big_h":
            f["steps"][0] = vfield(1, 2**31)
        elif mu == "flag_2":
            flags = bytearray(f["steps"][4][2:])
            flags[rnd.randrange(len(flags))] = 2
            f["steps"][4] = bfield(5, bytes(flags))
        elif mu == "nan_f64" and "physics" in f:
            f64 = bytearray(f["physics"][5][3:])  # key + a two-byte length
            struct.pack_into("<d", f64, 8 * rnd.randrange(len(f64) // 8), float("nan"))
            f["physics"][5] = bfield(12, bytes(f64))
        elif mu == "no_physics_sizes" and "physics" in f:
            f["physics"] = f["physics"][5:]
    payload = assemble(f, order)
    if "cut" in mutations:
        payload = payload[:rnd.randrange(len(payload))]
    m, got = judged_alike(payload, *dims)
    if set(mutations) <= BENIGN and dims[0] in (None, 2):
        assert isinstance(m, SegmentHeader) and isinstance(got, Segment)


@settings(max_examples=300, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(st.binary(max_size=64), st.integers(0, 600))
def test_random_bytes_anywhere_are_judged_as_python_judges_them(junk, at):
    payload = assemble(fields())
    at = min(at, len(payload))
    judged_alike(payload[:at] + junk + payload[at:])
    judged_alike(junk)


# ---- the learner's setting ----------------------------------------------------------------------
def test_the_learner_checks_segments_as_learner_segment_check_says(monkeypatch):
    assert resolve_segment_check("auto") is True and resolve_segment_check("native") is True
    assert resolve_segment_check("python") is False
    monkeypatch.setenv("CC", "/nonexistent/cc")
    codec.native_scan.cache_clear()
    try:
        with pytest.warns(RuntimeWarning, match="checked in Python"):
            assert resolve_segment_check("auto") is False
        with pytest.raises(ConfigError, match="learner.segment_check") as e:
            resolve_segment_check("native")
        assert "/nonexistent/cc" in str(e.value)
        assert resolve_segment_check("python") is False
    finally:
        monkeypatch.undo()
        codec.native_scan.cache_clear()
    assert native_scan()[0] is not None


def test_a_learner_told_to_use_the_scan_where_none_builds_stops_naming_the_key(tmp_path):
    r, effective = start_without_compiler(tmp_path, "learner", "learner.segment_check", "--steps", "10")
    assert r.returncode == 2, r.stderr[-1500:]
    assert "learner.segment_check" in r.stderr and "/nonexistent/cc" in r.stderr
    assert effective["learner"]["segment_check"] == "native"
