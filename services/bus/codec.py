"""Codecs between wire messages and numpy / trend_core objects, with validation.

Every decoder raises :class:`BadMessage` with a short machine-readable reason; receivers count
reasons and drop the message (see :class:`DropCounter`). Nothing malformed reaches trend_core.
"""

from __future__ import annotations

import ctypes
import functools
import math
import threading
import warnings
from collections import Counter
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import NamedTuple

import numpy as np

from services.bus import trend_pb2 as pb
from trend_core import native_build
from trend_core.segments import Segment, SegmentPhysics
from trend_core.teacher import NO_PREFERENCE

MAX_ARRAY_BYTES = 16 * 1024 * 1024
ALLOWED_DTYPES = {"<f4", "<f8", "|b1", "<i4", "<i8", "|u1"}


class BadMessage(ValueError):
    def __init__(self, reason: str, detail: str = ""):
        super().__init__(f"{reason}: {detail}" if detail else reason)
        self.reason = reason


class DropCounter:
    """Thread-safe count of dropped messages by reason (read by metrics and tests)."""

    def __init__(self):
        self._lock = threading.Lock()
        self._counts: Counter[str] = Counter()

    def add(self, reason: str) -> None:
        with self._lock:
            self._counts[reason] += 1

    def snapshot(self) -> dict[str, int]:
        with self._lock:
            return dict(self._counts)

    @property
    def total(self) -> int:
        with self._lock:
            return sum(self._counts.values())


# ---- counts ---------------------------------------------------------------------------------
# Step counts and policy versions travel as uint64 but are logged as metric steps and floats: above
# 2^53 they are exact in neither, and no run comes near it, so a larger value is a damaged or forged
# message. Query ids (a learner's start time in ms << 20, ~2^60) only need to fit SQLite's INTEGER.
MAX_COUNT = 2**53
MAX_ID = 2**63 - 1


def check_count(value: int, name: str, limit: int = MAX_COUNT) -> int:
    if value > limit:
        raise BadMessage("out_of_range", f"{name}: {value}")
    return int(value)


# ---- arrays ---------------------------------------------------------------------------------
def encode_array(a: np.ndarray, out: pb.Array | None = None) -> pb.Array:
    a = np.asarray(a, order="C")  # not ascontiguousarray: it makes a 0-d array 1-d
    if a.dtype.byteorder == ">":
        a = a.astype(a.dtype.newbyteorder("<"))
    msg = out if out is not None else pb.Array()
    msg.dtype = a.dtype.str
    msg.shape[:] = a.shape
    msg.data = a.tobytes()
    return msg


_DTYPES = {d: np.dtype(d) for d in ALLOWED_DTYPES}


def decode_array(msg: pb.Array, name: str, dtype: str | None = None, shape: tuple | None = None,
                 finite: bool = True, copy: bool = True) -> np.ndarray:
    """Validate and decode an Array. ``shape`` entries of None match any size; ``copy=False`` gives a
    read-only view of the message's bytes (for checks whose result is dropped). (Written lean: it
    runs for every array of every message, so per-call Python overhead is the cost.)"""
    ds = msg.dtype
    dt = _DTYPES.get(ds)
    if dt is None or (dtype is not None and ds != dtype):
        raise BadMessage("bad_dtype", f"{name}: {ds!r}" + (f", expected {dtype!r}" if dtype else ""))
    shp = tuple(msg.shape)
    nbytes = math.prod(shp) * dt.itemsize
    if nbytes > MAX_ARRAY_BYTES:
        raise BadMessage("too_large", f"{name}: {nbytes} bytes")
    data = msg.data
    if len(data) != nbytes:
        raise BadMessage("bad_size", f"{name}: {len(data)} bytes for shape {shp} {ds}")
    if shape is not None:
        if len(shp) != len(shape):
            raise BadMessage("bad_shape", f"{name}: {shp}, expected {shape}")
        for e, got in zip(shape, shp, strict=True):
            if e is not None and e != got:
                raise BadMessage("bad_shape", f"{name}: {shp}, expected {shape}")
    try:
        arr = np.frombuffer(data, dtype=dt).reshape(shp)
        if copy:
            arr = arr.copy()  # writable, independent of the message
    except ValueError:  # a zero-size array whose other sides multiply past what numpy can index
        raise BadMessage("too_large", f"{name}: shape {shp}") from None
    if finite and dt.kind == "f":
        _finite(arr.reshape(-1), name)
    return arr


# ---- segments -------------------------------------------------------------------------------
# A segment travels as one float32 block (obs, actions, rewards), one byte per flag (successes,
# terminals) and one float64 block of physics, each laid out by a few sizes: a receiver checks it
# with one length check and one finiteness check per block, where one Array per field cost a
# dozen Python-level checks per segment (the receiver's share of bench/transport.py).
_F4, _F8, _BOOL = np.dtype("<f4"), np.dtype("<f8"), np.dtype(bool)
_max, _min = np.maximum.reduce, np.minimum.reduce  # the ufuncs' reduce, without ndarray.max's wrapper


def _raw(a, dtype: np.dtype) -> bytes:
    """``a``'s values as ``dtype`` in C order: one ``tobytes`` when it already is such an array."""
    if type(a) is np.ndarray and a.dtype == dtype:
        return a.tobytes()  # C order whatever a's strides (a view into the recorder's rows included)
    return np.asarray(a, dtype).tobytes()


def encode_segment(seg: Segment, run: str, task: str, seq: int = 0, episode_end: bool = False,
                   out: pb.Segment | None = None) -> pb.Segment:
    m = out if out is not None else pb.Segment()
    m.run, m.actor, m.episode, m.t0 = run, seg.actor, seg.episode, seg.t0
    m.policy_version, m.task, m.seq, m.episode_end = seg.policy_version, task, seq, episode_end
    obs, acts = seg.obs, seg.actions
    st = m.steps
    st.length, st.obs_dim, st.act_dim = len(acts), obs.shape[-1], acts.shape[-1]
    # one bytes join per block: the values of each field (bool as one byte 0/1) side by side
    st.f32 = b"".join((_raw(obs, _F4), _raw(acts, _F4), _raw(seg.rewards, _F4)))
    st.flags = _raw(seg.successes, _BOOL) + _raw(seg.terminals, _BOOL)
    if isinstance(seg.physics, RawPhysics):
        raw = seg.physics.payload
        if isinstance(raw, bytes | memoryview):
            m.physics.ParseFromString(raw)
        else:
            m.physics.CopyFrom(raw)
    elif seg.physics is not None:
        encode_physics(seg.physics, m.physics)
    return m


def encode_physics(p: SegmentPhysics, out: pb.Physics) -> pb.Physics:
    qpos, qvel = np.asarray(p.qpos), np.asarray(p.qvel)
    out.nq, out.nv, out.nmocap = qpos.shape[-1], qvel.shape[-1], np.shape(p.mocap_pos)[-2]
    out.nbody, out.nsite = len(p.body_pos), len(p.site_pos)
    out.f64 = b"".join([_raw(getattr(p, f), _F8) for f in PHYSICS_FIELDS])
    return out


PHYSICS_FIELDS = ("qpos", "qvel", "mocap_pos", "mocap_quat", "body_pos", "site_pos")


def encode_segment_arrays(seg: Segment, run: str, task: str, seq: int = 0, episode_end: bool = False) -> pb.Segment:
    """The layout earlier senders wrote (one Array per field): no sender writes it any more; the
    tests and the fuzzer use it to prove that receivers still read it (old label stores, old
    checkpoints' forwarded physics, actors of an older release)."""
    m = pb.Segment(run=run, actor=seg.actor, episode=seg.episode, t0=seg.t0, policy_version=seg.policy_version,
                   task=task, seq=seq, episode_end=episode_end)
    encode_array(seg.obs.astype(np.float32, copy=False), m.obs)
    encode_array(seg.actions.astype(np.float32, copy=False), m.actions)
    encode_array(seg.rewards.astype(np.float32, copy=False), m.rewards)
    encode_array(seg.successes.astype(bool, copy=False), m.successes)
    encode_array(seg.terminals.astype(bool, copy=False), m.terminals)
    if seg.physics is not None and not isinstance(seg.physics, RawPhysics):
        for f in PHYSICS_FIELDS:
            encode_array(np.asarray(getattr(seg.physics, f), np.float64), getattr(m.physics, f))
    return m


@dataclass
class RawPhysics:
    """Physics of a segment as received, not decoded (the learner never renders): the protobuf
    sub-message itself, or its serialised bytes (a view into the received payload where the native
    scan found it: no copy; like the message, which holds its whole payload's arena, it keeps the
    payload alive)."""

    payload: pb.Physics | bytes | memoryview

    def serialized(self) -> bytes:
        p = self.payload
        return p if isinstance(p, bytes) else bytes(p) if isinstance(p, memoryview) else p.SerializeToString()

    def __reduce__(self):  # checkpoints pickle segments: store the bytes, not the message object
        return (RawPhysics, (self.serialized(),))


def _sized(data: bytes, n_values: int, dtype: np.dtype, name: str) -> np.ndarray:
    """``data`` as a read-only view of exactly ``n_values`` values, or BadMessage."""
    nbytes = n_values * dtype.itemsize
    if nbytes > MAX_ARRAY_BYTES:
        raise BadMessage("too_large", f"{name}: {nbytes} bytes")
    if len(data) != nbytes:
        raise BadMessage("bad_size", f"{name}: {len(data)} bytes for {n_values} values of {dtype.str}")
    return np.frombuffer(data, dtype)


def _all_finite(block: np.ndarray) -> bool:
    """Whether every value of the 1-d float ``block`` is finite: its largest and smallest values are
    (maximum and minimum propagate NaN). Two of numpy's own reductions: no temporary array, no
    overflow on huge finite values, and no BLAS call, whose threads stall a loaded machine."""
    return bool(block.size == 0 or (math.isfinite(_max(block)) and math.isfinite(_min(block))))


def _finite(block: np.ndarray, name: str) -> None:
    if not _all_finite(block):
        raise BadMessage("non_finite", name)


def _expect(got: int, want: int | None, name: str) -> None:
    if want is not None and got != want:
        raise BadMessage("bad_shape", f"{name}: {got}, expected {want}")


def decode_segment(m: pb.Segment, run: str, obs_dim: int | None = None, act_dim: int | None = None,
                   seg_len: int | None = None, task: str | None = None, physics: bool = True) -> Segment:
    if m.run != run:
        raise BadMessage("wrong_run", f"{m.run!r}")
    if task is not None and m.task != task:
        raise BadMessage("wrong_task", f"{m.task!r}")
    if not m.actor:
        raise BadMessage("missing_field", "actor")
    if m.HasField("steps"):
        obs, acts, rewards, succ, term = _decode_steps(m.steps, obs_dim, act_dim, seg_len)
    elif m.HasField("actions"):
        obs, acts, rewards, succ, term = _decode_step_arrays(m, obs_dim, act_dim, seg_len)
    else:
        raise BadMessage("missing_field", "steps")
    h = len(acts)
    phys = None
    if m.HasField("physics"):
        # Checked here either way, so a segment whose physics the labeller could not render is
        # dropped where it arrives (and counted) instead of spoiling a query later.
        if physics:
            phys = decode_physics(m.physics, h)
        else:  # the learner never renders: checked, then forwarded as received
            check_physics(m.physics, h)
            phys = RawPhysics(m.physics)
    return Segment(obs=obs, actions=acts, rewards=rewards, successes=succ, terminals=term, actor=m.actor,
                   episode=int(m.episode), t0=int(m.t0), policy_version=int(m.policy_version), physics=phys)


DECODE_BATCH = 16  # segments a caller hands decode_segments at a time: few enough to stay in cache


class SegmentHeader(NamedTuple):
    """A checked segment's scalar fields, read off the wire by the native scan (which builds no
    protobuf message): what a receiver reads of the message beside the Segment."""

    run: str
    actor: str
    task: str
    episode: int
    t0: int
    policy_version: int
    seq: int
    episode_end: bool


def decode_segments(payloads: Sequence[bytes], run: str, obs_dim: int | None = None, act_dim: int | None = None,
                    seg_len: int | None = None, task: str | None = None, native: bool | None = None,
                    ) -> list[tuple[pb.Segment | SegmentHeader | None, Segment | BadMessage]]:
    """Parse and check many serialised segments at once, as the learner does with what it drains:
    for each payload its message (None if unparseable; a :class:`SegmentHeader` where the native scan
    accepted it) and exactly what ``decode_segment(..., physics=False)`` gives for it, the Segment or
    the BadMessage it raises.

    ``native`` None: through the compiled scan (`native/segment_scan.c`) where it builds, else in
    Python (with one warning); True: the scan or RuntimeError; False: Python. The scan accepts a
    segment in the form current senders write that passes every check, straight from its bytes (no
    protobuf message, one copy of its float and flag blocks); every other payload is decoded here
    one at a time, so each bad segment is named as ``decode_segment`` names it.

    In Python, checked one at a time a segment costs a dozen numpy calls; here the float checks run
    once over a few segments of the same layout (a max and a min per float block, one |action|
    reduction) and the arrays are views of one copy. Size and flag checks stay per segment (they are
    byte lengths). A segment that fails them, or a group whose batch check fails, is decoded on its
    own. Callers hand it ``DECODE_BATCH`` payloads at a time (measured on the transport benchmark's
    segments: 16 at a time cost about 0.6 of one at a time, 200 at once more than 16), in a process
    whose freed heap stays mapped (``services.heap.keep_freed_heap``: without it each batch's joined
    blocks are fresh pages, and batches cost more than single segments)."""
    if native is not False:
        fn, why = native_scan()
        if fn is not None:
            return _scan_segments(fn, payloads, run, obs_dim, act_dim, seg_len, task)
        if native:
            raise RuntimeError(f"native segment scan unavailable: {why}")
        _warn_python(why)
    return _decode_segments_py(payloads, run, obs_dim, act_dim, seg_len, task)


# ---- the native scan ------------------------------------------------------------------------
_SCAN_SOURCE = Path(__file__).parent / "native" / "segment_scan.c"
# struct trend_expect and the row layout of native/segment_scan.c
(_R_OK, _R_H, _R_OD, _R_AD, _R_EPISODE, _R_T0, _R_VERSION, _R_SEQ, _R_END, _R_ACTOR_OFF, _R_ACTOR_LEN, _R_PHYS,
 _R_PHYS_OFF, _R_PHYS_LEN, _R_F32_OUT, _R_FLAGS_OUT, _R_TASK_OFF, _R_TASK_LEN, _R_COLS) = range(19)


class _Expect(ctypes.Structure):
    _fields_ = [("run", ctypes.c_char_p), ("run_len", ctypes.c_int64), ("task", ctypes.c_char_p),
                ("task_len", ctypes.c_int64), ("obs_dim", ctypes.c_int64), ("act_dim", ctypes.c_int64),
                ("seg_len", ctypes.c_int64)]


@functools.cache
def native_scan() -> tuple[ctypes._CFuncPtr | None, str]:
    """(the compiled segment scan, "") or (None, why it is not available). Once per process."""
    return native_build.load(_SCAN_SOURCE, "trend_scan_segments", ctypes.c_int,
                             [ctypes.c_int64, ctypes.c_void_p, ctypes.c_void_p, ctypes.c_void_p, ctypes.c_void_p,
                              ctypes.c_void_p, ctypes.c_int64, ctypes.c_void_p, ctypes.c_int64], little_endian=True)


def resolve_segment_check(setting: str) -> bool:
    """``learner.segment_check`` as ``decode_segments``' ``native`` (``native_build.resolve``)."""
    return native_build.resolve(setting, "python", native_scan, "learner.segment_check", "the segment scan",
                                "segments are checked in Python")


@functools.cache
def _warn_python(why: str) -> None:
    warnings.warn(f"segments are checked in Python, the native scan is unavailable ({why})", RuntimeWarning,
                  stacklevel=3)


@functools.lru_cache(maxsize=16)
def _expectation(run: str, obs_dim: int | None, act_dim: int | None, seg_len: int | None, task: str | None) -> _Expect:
    r, t = run.encode(), None if task is None else task.encode()
    e = _Expect(r, len(r), t, 0 if t is None else len(t), *(-1 if x is None else int(x)
                                                             for x in (obs_dim, act_dim, seg_len)))
    e._keep = (r, t)  # the struct points into these bytes
    return e


def _scan_segments(fn, payloads: Sequence[bytes], run: str, obs_dim, act_dim, seg_len, task) -> list:
    n = len(payloads)
    if n == 0:
        return []
    payloads = [p if type(p) is bytes else bytes(p) for p in payloads]
    lens = [len(p) for p in payloads]
    size = sum(lens)  # a segment's blocks are smaller than its payload
    rows = np.empty((n, _R_COLS), np.uint64)
    f32, flags = np.empty(size // 4, _F4), np.empty(size // 2, np.uint8)  # the accepted segments' one copy
    if fn(n, (ctypes.c_char_p * n)(*payloads), (ctypes.c_int64 * n)(*lens),
          ctypes.byref(_expectation(run, obs_dim, act_dim, seg_len, task)), rows.ctypes.data, f32.ctypes.data,
          len(f32), flags.ctypes.data, len(flags)) != _R_COLS:
        raise RuntimeError("native segment scan: row layout differs from codec.py's")
    out: list = [None] * n
    accepted = []  # (index, row, actor, task)
    for i, r in enumerate(rows.tolist()):
        names = _names(payloads[i], r, task) if r[_R_OK] else None
        if names is not None:
            accepted.append((i, r, *names))
            continue
        try:  # not the scan's to take: decoded here, exactly as one at a time
            m = parse(pb.Segment, payloads[i])
        except BadMessage as e:
            out[i] = (None, e)
            continue
        out[i] = (m, _one(m, run, obs_dim, act_dim, seg_len, task))
    if not accepted:
        return out
    # Trimmed to what was copied (in place, before any view): the arrays keep these blocks alive in the pool.
    *_, (_i, last, _a, _t) = accepted
    f32.resize(last[_R_F32_OUT] + _n_f32(last), refcheck=False)
    flags.resize(last[_R_FLAGS_OUT] + 2 * last[_R_H], refcheck=False)
    flags = flags.view(_BOOL)
    for (i, r, actor, seg_task), arrays in zip(accepted, _step_arrays(accepted, f32, flags), strict=True):
        physics = None
        if r[_R_PHYS]:  # a view into the payload (the message would have held all of it too)
            physics = RawPhysics(memoryview(payloads[i])[r[_R_PHYS_OFF]:r[_R_PHYS_OFF] + r[_R_PHYS_LEN]])
        out[i] = (SegmentHeader(run, actor, seg_task, r[_R_EPISODE], r[_R_T0], r[_R_VERSION], r[_R_SEQ],
                                bool(r[_R_END])),
                  Segment(*arrays, actor, r[_R_EPISODE], r[_R_T0], r[_R_VERSION], physics))
    return out


def _names(payload: bytes, r: list[int], task: str | None) -> tuple[str, str] | None:
    """An accepted segment's actor and task, or None where they are not UTF-8 (protobuf's verdict then)."""
    try:
        actor = payload[r[_R_ACTOR_OFF]:r[_R_ACTOR_OFF] + r[_R_ACTOR_LEN]].decode()
        if task is None:
            task = payload[r[_R_TASK_OFF]:r[_R_TASK_OFF] + r[_R_TASK_LEN]].decode()
    except UnicodeDecodeError:
        return None
    return actor, task


def _n_f32(r: list[int]) -> int:
    h, od, ad = r[_R_H], r[_R_OD], r[_R_AD]
    return (h + 1) * od + h * ad + h


def _step_arrays(accepted: list, f32: np.ndarray, flags: np.ndarray) -> list[tuple]:
    """(obs, actions, rewards, successes, terminals) of each accepted segment: views of the blocks the scan
    copied back to back."""
    layouts = {(r[_R_H], r[_R_OD], r[_R_AD]) for _i, r, *_ in accepted}
    if len(layouts) == 1:  # the usual drain: rows of one array per block, so each field is a row's slice
        (h, od, ad), k = layouts.pop(), len(accepted)
        n_obs, n_act = (h + 1) * od, h * ad
        f, fl = f32.reshape(k, -1), flags.reshape(k, 2 * h)
        obs, acts = f[:, :n_obs].reshape(k, h + 1, od), f[:, n_obs:n_obs + n_act].reshape(k, h, ad)
        rews, succ, term = f[:, n_obs + n_act:], fl[:, :h], fl[:, h:]
        return [(obs[j], acts[j], rews[j], succ[j], term[j]) for j in range(k)]
    out = []
    for _i, r, *_ in accepted:
        h, od, ad, o, g = r[_R_H], r[_R_OD], r[_R_AD], r[_R_F32_OUT], r[_R_FLAGS_OUT]
        a, b = o + (h + 1) * od, o + (h + 1) * od + h * ad
        out.append((f32[o:a].reshape(h + 1, od), f32[a:b].reshape(h, ad), f32[b:b + h], flags[g:g + h],
                    flags[g + h:g + 2 * h]))
    return out


def _decode_segments_py(payloads: Sequence[bytes], run: str, obs_dim: int | None, act_dim: int | None,
                        seg_len: int | None, task: str | None) -> list:
    out: list = [None] * len(payloads)
    groups: dict[tuple[int, int, int], list] = {}  # layout (h, obs_dim, act_dim) -> its segments
    for i, payload in enumerate(payloads):
        try:
            m = parse(pb.Segment, payload)
        except BadMessage as e:
            out[i] = (None, e)
            continue
        cheap = _cheap_checks(m, run, obs_dim, act_dim, seg_len, task)
        if cheap is None:
            out[i] = (m, _one(m, run, obs_dim, act_dim, seg_len, task))
        else:
            groups.setdefault(cheap[0], []).append((i, m, *cheap[1:]))
    for (h, od, ad), members in groups.items():
        _decode_chunk(members, h, od, ad, out, run, obs_dim, act_dim, seg_len, task)
    return out


def _decode_chunk(members: list, h: int, od: int, ad: int, out: list, run: str, obs_dim: int | None,
                  act_dim: int | None, seg_len: int | None, task: str | None) -> None:
    """Check segments of one layout that passed ``_cheap_checks`` together and write their results
    into ``out``."""
    n_obs, n_act = (h + 1) * od, h * ad
    # Joined into a bytearray: the one copy, writable and independent of the messages.
    f = np.frombuffer(bytearray().join(x[2] for x in members), _F4)
    phys = [x[4] for x in members if x[4] is not None]
    f64 = np.frombuffer(b"".join(phys), _F8) if phys else None
    ok = _all_finite(f) and (f64 is None or _all_finite(f64))
    f = f.reshape(len(members), -1)
    if ok and n_act:
        ok = _max(np.abs(f[:, n_obs:n_obs + n_act]), axis=None) <= 1.0 + 1e-6
    if not ok:  # some segment here is bad: find it, and keep the others
        for i, m, *_ in members:
            out[i] = (m, _one(m, run, obs_dim, act_dim, seg_len, task))
        return
    flags = np.frombuffer(bytearray().join(x[3] for x in members), bool).reshape(len(members), 2 * h)
    obs, acts = f[:, :n_obs].reshape(-1, h + 1, od), f[:, n_obs:n_obs + n_act].reshape(-1, h, ad)
    rewards = f[:, n_obs + n_act:]
    for k, (i, m, _f, _fl, p) in enumerate(members):
        out[i] = (m, Segment(obs=obs[k], actions=acts[k], rewards=rewards[k], successes=flags[k, :h],
                             terminals=flags[k, h:], actor=m.actor, episode=int(m.episode), t0=int(m.t0),
                             policy_version=int(m.policy_version),
                             physics=None if p is None else RawPhysics(m.physics)))


def _one(m: pb.Segment, run: str, obs_dim, act_dim, seg_len, task) -> Segment | BadMessage:
    try:
        return decode_segment(m, run, obs_dim, act_dim, seg_len, task, physics=False)
    except BadMessage as e:
        return e


def _cheap_checks(m: pb.Segment, run: str, obs_dim, act_dim, seg_len, task):
    """For a packed segment that passes every check of ``decode_segment`` except the float ones:
    its layout (h, obs_dim, act_dim), float bytes, flag bytes and physics float bytes (None if it
    has no physics). None for anything else, which then goes the one-at-a-time way."""
    if m.run != run or (task is not None and m.task != task) or not m.actor or not m.HasField("steps"):
        return None
    st = m.steps
    h, od, ad = st.length, st.obs_dim, st.act_dim
    if (h == 0 or (seg_len is not None and h != seg_len) or (obs_dim is not None and od != obs_dim)
            or (act_dim is not None and ad != act_dim)):
        return None
    f32, flags = st.f32, st.flags
    n = 4 * ((h + 1) * od + h * ad + h)
    if n > MAX_ARRAY_BYTES or len(f32) != n or len(flags) != 2 * h or flags.translate(None, b"\x00\x01"):
        return None
    f64 = None
    if m.HasField("physics"):
        p = m.physics
        nq, nv, nm = p.nq, p.nv, p.nmocap
        if nq == 0 or nv == 0:  # also every earlier sender's one-Array-per-field physics
            return None
        f64 = p.f64
        n = 8 * ((h + 1) * (nq + nv + 7 * nm) + 3 * (p.nbody + p.nsite))
        if n > MAX_ARRAY_BYTES or len(f64) != n:
            return None
    return (h, od, ad), f32, flags, f64


def _decode_steps(st: pb.Steps, obs_dim: int | None, act_dim: int | None, seg_len: int | None):
    h, od, ad = st.length, st.obs_dim, st.act_dim
    if h == 0:
        raise BadMessage("bad_shape", "empty segment")
    _expect(h, seg_len, "segment length")
    _expect(od, obs_dim, "obs_dim")
    _expect(ad, act_dim, "act_dim")
    n_obs, n_act = (h + 1) * od, h * ad
    f = _sized(st.f32, n_obs + n_act + h, _F4, "steps.f32")
    _finite(f, "steps.f32")
    raw_flags = st.flags
    if len(raw_flags) != 2 * h:
        raise BadMessage("bad_size", f"steps.flags: {len(raw_flags)} bytes for {2 * h} values of |u1")
    if raw_flags.translate(None, b"\x00\x01"):  # any byte that is not 0 or 1 survives the deletion
        raise BadMessage("bad_value", "steps.flags: not 0 or 1")
    # finite already, so one reduction of |a| checks both bounds
    if n_act and _max(np.abs(f[n_obs:n_obs + n_act])) > 1.0 + 1e-6:
        raise BadMessage("out_of_range", "actions outside [-1, 1]")
    # writable and independent of the message; the fields below are views of these two copies
    f, flags = f.copy(), np.frombuffer(raw_flags, bool).copy()
    return (f[:n_obs].reshape(h + 1, od), f[n_obs:n_obs + n_act].reshape(h, ad), f[n_obs + n_act:],
            flags[:h], flags[h:])


def true_return(m: pb.Segment) -> float:
    """The sum of a stored (already validated) segment's ground-truth rewards, in either layout,
    without decoding the rest."""
    if m.HasField("steps"):
        h = m.steps.length
        rewards = np.frombuffer(m.steps.f32, _F4)[-h:] if h else np.zeros(0, _F4)
    else:
        rewards = np.frombuffer(m.rewards.data, _F4)
    return float(rewards.sum())


def _decode_step_arrays(m: pb.Segment, obs_dim: int | None, act_dim: int | None, seg_len: int | None):
    """Earlier senders' layout: one Array per field."""
    acts = decode_array(m.actions, "actions", "<f4", (seg_len, act_dim))
    h = acts.shape[0]
    if h == 0:
        raise BadMessage("bad_shape", "empty segment")
    obs = decode_array(m.obs, "obs", "<f4", (h + 1, obs_dim))
    rewards = decode_array(m.rewards, "rewards", "<f4", (h,))
    succ = decode_array(m.successes, "successes", "|b1", (h,))
    term = decode_array(m.terminals, "terminals", "|b1", (h,))
    if acts.size and _max(np.abs(acts), axis=None) > 1.0 + 1e-6:
        raise BadMessage("out_of_range", "actions outside [-1, 1]")
    return obs, acts, rewards, succ, term


def _physics_block(p: pb.Physics, h: int) -> tuple[np.ndarray, tuple[int, ...]]:
    """The packed physics block as a checked read-only view, and its fields' value counts."""
    nq, nv, nm, nb, ns = p.nq, p.nv, p.nmocap, p.nbody, p.nsite
    if nq == 0 or nv == 0:
        raise BadMessage("bad_shape", f"physics: nq {nq}, nv {nv}")
    s = h + 1
    sizes = (s * nq, s * nv, s * nm * 3, s * nm * 4, nb * 3, ns * 3)
    f = _sized(p.f64, sum(sizes), _F8, "physics.f64")
    _finite(f, "physics.f64")
    return f, sizes


def _packed(p: pb.Physics) -> bool:
    return bool(p.nq or p.f64) or not p.HasField("qpos")


def check_physics(p: pb.Physics, h: int) -> None:
    """What :func:`decode_physics` checks, without building the arrays (the learner forwards physics)."""
    if _packed(p):
        _physics_block(p, h)
    else:
        _decode_physics_arrays(p, h, copy=False)


def decode_physics(p: pb.Physics, h: int, copy: bool = True) -> SegmentPhysics:
    """A segment's MuJoCo state (h + 1 steps), checked for size, shape and finiteness."""
    if not _packed(p):
        return _decode_physics_arrays(p, h, copy)
    f, sizes = _physics_block(p, h)
    if copy:
        f = f.copy()  # writable, independent of the message; the fields are views of this one copy
    s, nq, nv, nm, nb, ns = h + 1, p.nq, p.nv, p.nmocap, p.nbody, p.nsite
    a = sizes[0]
    b = a + sizes[1]
    c = b + sizes[2]
    d = c + sizes[3]
    e = d + sizes[4]
    return SegmentPhysics(qpos=f[:a].reshape(s, nq), qvel=f[a:b].reshape(s, nv), mocap_pos=f[b:c].reshape(s, nm, 3),
                          mocap_quat=f[c:d].reshape(s, nm, 4), body_pos=f[d:e].reshape(nb, 3),
                          site_pos=f[e:].reshape(ns, 3))


def _decode_physics_arrays(p: pb.Physics, h: int, copy: bool) -> SegmentPhysics:
    """Earlier senders' layout: one Array per field."""
    return SegmentPhysics(
        qpos=decode_array(p.qpos, "qpos", "<f8", (h + 1, None), copy=copy),
        qvel=decode_array(p.qvel, "qvel", "<f8", (h + 1, None), copy=copy),
        mocap_pos=decode_array(p.mocap_pos, "mocap_pos", "<f8", (h + 1, None, 3), copy=copy),
        mocap_quat=decode_array(p.mocap_quat, "mocap_quat", "<f8", (h + 1, None, 4), copy=copy),
        body_pos=decode_array(p.body_pos, "body_pos", "<f8", (None, 3), copy=copy),
        site_pos=decode_array(p.site_pos, "site_pos", "<f8", (None, 3), copy=copy),
    )


def parse(cls, payload: bytes):
    """Parse protobuf bytes, turning any decode error into BadMessage('undecodable')."""
    msg = cls()
    try:
        msg.ParseFromString(payload)
    except Exception as e:  # protobuf raises DecodeError and sometimes others on garbage
        raise BadMessage("undecodable", type(e).__name__) from None
    return msg


# ---- labels ---------------------------------------------------------------------------------
_CHOICE_TO_Y = {pb.PreferenceLabel.FIRST: 0.0, pb.PreferenceLabel.SECOND: 1.0, pb.PreferenceLabel.EQUAL: 0.5,
                pb.PreferenceLabel.NO_PREFERENCE: NO_PREFERENCE}
_Y_TO_CHOICE = {v: k for k, v in _CHOICE_TO_Y.items()}


def label_to_y(label: pb.PreferenceLabel) -> float:
    try:
        return _CHOICE_TO_Y[label.choice]
    except KeyError:
        raise BadMessage("bad_choice", str(label.choice)) from None


def y_to_choice(y: float) -> int:
    return _Y_TO_CHOICE[float(y)]
