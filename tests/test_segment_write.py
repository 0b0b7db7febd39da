"""The compiled segment writer (`services/bus/native/segment_write.c`): what it writes from a
recorder's buffers is byte for byte what protobuf serialises for the same segment (any sizes, any
float values, partial segments, with and without physics, names and counters up to their fields'
limits), it is the writer that wrote it (not the protobuf fallback), values it does not take fail
exactly as protobuf fails, and ``actor.segment_write`` chooses it as the other native settings do."""

from __future__ import annotations

from types import SimpleNamespace

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from services.bus import segment_write
from services.bus.codec import decode_segments, encode_segment, native_scan
from services.bus.segment_write import SegmentWriter, native_writer, resolve_segment_write
from tests.native_helpers import start_without_compiler
from trend_core.config import ConfigError
from trend_core.segments import SegmentRecorder

pytestmark = pytest.mark.skipif(native_writer()[0] is None, reason="no C compiler for the native segment writer")


class FakeEnv:
    """What the recorder asks of an env (state rows and placement), with values from ``rng``."""

    def __init__(self, rng: np.random.Generator, nq: int = 5, nv: int = 4, nmocap: int = 1, nbody: int = 6,
                 nsite: int = 3, special: bool = False):
        self.rng, self.special = rng, special
        self.state_layout, self.state_size = (nq, nv, nmocap), nq + nv + 7 * nmocap
        self.nbody, self.nsite = nbody, nsite

    def _values(self, shape) -> np.ndarray:
        v = self.rng.standard_normal(shape)
        if self.special and v.size:  # what a diverging simulation writes: the wire carries it as is
            v.flat[self.rng.integers(v.size)] = self.rng.choice([np.nan, np.inf, -np.inf, -0.0, 5e-324])
        return v

    def capture_into(self, row: np.ndarray) -> None:
        row[:] = self._values(len(row))

    def placement(self):
        return SimpleNamespace(body_pos=self._values((self.nbody, 3)), site_pos=self._values((self.nsite, 3)))


def record(rec: SegmentRecorder, rng: np.random.Generator, steps: int, obs_dim: int, act_dim: int, env=None,
           t0: int = 0) -> None:
    rec.start(rng.standard_normal(obs_dim).astype(np.float32), env, t0=t0)
    for t in range(steps):
        rec.record(rng.uniform(-1, 1, act_dim), rng.standard_normal(obs_dim), float(rng.standard_normal()),
                   bool(rng.integers(2)), env)
        del t


def protobuf_bytes(rec: SegmentRecorder, run: str, actor: str, task: str, episode: int, version: int, seq: int,
                   end: bool) -> bytes:
    return encode_segment(rec.emit(actor, episode, version), run, task, seq, end).SerializeToString()


def native_only(writer: SegmentWriter, monkeypatch) -> None:
    """The protobuf fallback fails the test: what ``writer`` returns is the compiled writer's."""
    def fail(*a, **k):
        raise AssertionError("the protobuf fallback wrote this segment")
    monkeypatch.setattr(writer, "_protobuf", fail)


names = st.text(st.characters(blacklist_categories=("Cs",)), max_size=12)
u64 = st.one_of(st.integers(0, 3), st.integers(0, 2**64 - 1))


@settings(max_examples=150, deadline=None)
@given(seed=st.integers(0, 2**32 - 1), seg_len=st.integers(1, 60), fill=st.floats(0, 1), obs_dim=st.integers(0, 40),
       act_dim=st.integers(1, 6), physics=st.booleans(), special=st.booleans(), run=names, actor=names, task=names,
       episode=u64, version=u64, seq=u64, t0=st.one_of(st.just(0), st.integers(0, 2**32 - 1)), end=st.booleans(),
       layout=st.tuples(st.integers(0, 9), st.integers(0, 9), st.integers(0, 2), st.integers(0, 8), st.integers(0, 5)))
def test_the_writer_writes_what_protobuf_serialises(seed, seg_len, fill, obs_dim, act_dim, physics, special, run,
                                                     actor, task, episode, version, seq, t0, end, layout):
    rng = np.random.default_rng(seed)
    nq, nv, nm, nbody, nsite = layout
    env = FakeEnv(rng, nq, nv, nm, nbody, nsite, special) if physics else None
    rec = SegmentRecorder(seg_len, record_physics=physics)
    steps = max(1, round(fill * seg_len))  # a segment cut short by its episode's end included
    record(rec, rng, steps, obs_dim, act_dim, env, t0)
    if special:
        if obs_dim:
            rec.obs[rng.integers(steps + 1), rng.integers(obs_dim)] = rng.choice([np.nan, -np.inf, -0.0])
        rec.rewards[rng.integers(steps)] = rng.choice([np.nan, np.inf, -0.0])
    w = SegmentWriter(run, actor, task)
    got = w.write(rec, episode, version, seq, end)
    assert got == protobuf_bytes(rec, run, actor, task, episode, version, seq, end)


def test_the_compiled_writer_writes_it_and_reuses_the_recorders_buffers(monkeypatch):
    rng = np.random.default_rng(1)
    w = SegmentWriter("run-1", "actor-3", "button-press-v3")
    assert w.native
    recs = [SegmentRecorder(50), SegmentRecorder(50, record_physics=False)]
    envs = [FakeEnv(rng, 17, 16, 1, 40, 12), None]
    expected = []
    for k in range(6):  # the actor's pattern: recorders alternate, each reused, placements change
        for rec, env in zip(recs, envs, strict=True):
            record(rec, rng, 50 if k % 3 else 17, 39, 4, env, t0=50 * k)
            expected.append(protobuf_bytes(rec, "run-1", "actor-3", "button-press-v3", k, 2 * k, k, k == 5))
    rng = np.random.default_rng(1)
    native_only(w, monkeypatch)
    got = []
    for k in range(6):
        for rec, env in zip(recs, envs, strict=True):
            if env is not None:
                env.rng = rng
            record(rec, rng, 50 if k % 3 else 17, 39, 4, env, t0=50 * k)
            got.append(w.write(rec, k, 2 * k, k, k == 5))
    assert got == expected
    assert len(w._sources) == 2  # one struct per recorder, built once


def test_a_placement_whose_arrays_are_replaced_is_read_anew(monkeypatch):
    rng = np.random.default_rng(5)
    rec, w = SegmentRecorder(20), SegmentWriter("r", "a", "t")
    record(rec, rng, 20, 7, 3, FakeEnv(rng, 5, 4, 1, 6, 3))
    native_only(w, monkeypatch)
    first = w.write(rec, 0, 0, 0)
    rec.placement.body_pos = rng.standard_normal((6, 3))  # same Placement object, new array
    second = w.write(rec, 0, 0, 0)
    monkeypatch.undo()
    assert first != second and second == protobuf_bytes(rec, "r", "a", "t", 0, 0, 0, False)


def test_a_segment_the_writer_wrote_is_taken_by_the_receivers_scan():
    if native_scan()[0] is None:
        pytest.skip("no native segment scan")
    rng = np.random.default_rng(2)
    rec, w = SegmentRecorder(50), SegmentWriter("r", "a0", "button-press-v3")
    record(rec, rng, 50, 39, 4, FakeEnv(rng, 17, 16, 1, 40, 12))
    [(header, seg)] = decode_segments([w.write(rec, 4, 9, 12, False)], "r", 39, 4, 50, native=True)
    assert type(header).__name__ == "SegmentHeader" and (header.episode, header.seq) == (4, 12)
    np.testing.assert_array_equal(seg.obs, rec.obs)
    np.testing.assert_array_equal(seg.actions, rec.actions)


def test_values_the_writer_does_not_take_fail_as_protobuf_fails():
    rng = np.random.default_rng(3)
    rec, w = SegmentRecorder(5, record_physics=False), SegmentWriter("r", "a", "t")
    record(rec, rng, 5, 3, 2, t0=2**32)  # t0 is a uint32 on the wire
    with pytest.raises(ValueError) as ours:
        w.write(rec, 0, 0, 0)
    with pytest.raises(ValueError) as theirs:
        protobuf_bytes(rec, "r", "a", "t", 0, 0, 0, False)
    assert str(ours.value) == str(theirs.value)
    record(rec, rng, 5, 3, 2)
    for episode, version, seq in ((2**64, 0, 0), (0, -1, 0), (0, 0, -(2**70))):  # protobuf's error, never wrapped
        with pytest.raises(ValueError):
            w.write(rec, episode, version, seq)


def test_a_segment_larger_than_the_buffer_grows_it_once():
    rng = np.random.default_rng(4)
    rec, w = SegmentRecorder(400), SegmentWriter("r", "a", "t")
    record(rec, rng, 400, 60, 8, FakeEnv(rng, 30, 30, 2, 80, 40))
    first = w.write(rec, 1, 1, 1)
    assert len(first) > 1 << 16 and len(w._out) == len(first)
    assert first == protobuf_bytes(rec, "r", "a", "t", 1, 1, 1, False) == w.write(rec, 1, 1, 1)


def test_the_actor_encodes_segments_as_actor_segment_write_says(monkeypatch):
    assert resolve_segment_write("auto") is True and resolve_segment_write("native") is True
    assert resolve_segment_write("python") is False
    assert not SegmentWriter("r", "a", "t", native=False).native
    monkeypatch.setenv("CC", "/nonexistent/cc")
    segment_write.native_writer.cache_clear()
    try:
        with pytest.warns(RuntimeWarning, match="encoded through protobuf"):
            assert resolve_segment_write("auto") is False
        with pytest.raises(ConfigError, match="actor.segment_write") as e:
            resolve_segment_write("native")
        assert "/nonexistent/cc" in str(e.value)
    finally:
        monkeypatch.undo()
        segment_write.native_writer.cache_clear()
    assert native_writer()[0] is not None


def test_an_actor_told_to_use_the_writer_where_none_builds_stops_naming_the_key(tmp_path):
    r, effective = start_without_compiler(tmp_path, "actor", "actor.segment_write", TREND_ACTOR__POLICY_KERNEL="numpy")
    assert r.returncode == 2, r.stderr[-1500:]
    assert "actor.segment_write" in r.stderr and "/nonexistent/cc" in r.stderr
    assert effective["actor"]["segment_write"] == "native"
