"""Codecs between wire messages and numpy / trend_core objects, with validation.

Every decoder raises :class:`BadMessage` with a short machine-readable reason; receivers count
reasons and drop the message (see :class:`DropCounter`). Nothing malformed reaches trend_core.
"""

from __future__ import annotations

import math
import threading
from collections import Counter
from dataclasses import dataclass

import numpy as np

from services.bus import trend_pb2 as pb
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
    # One reduction: a NaN or inf anywhere (or a sum overflowing float range) makes the sum non-finite.
    if finite and dt.kind == "f" and arr.size and not math.isfinite(arr.sum(dtype=np.float64)):
        raise BadMessage("non_finite", name)
    return arr


# ---- segments -------------------------------------------------------------------------------
def encode_segment(seg: Segment, run: str, task: str, seq: int = 0, episode_end: bool = False,
                   out: pb.Segment | None = None) -> pb.Segment:
    m = out if out is not None else pb.Segment()
    m.run, m.actor, m.episode, m.t0 = run, seg.actor, seg.episode, seg.t0
    m.policy_version, m.task, m.seq, m.episode_end = seg.policy_version, task, seq, episode_end
    encode_array(seg.obs.astype(np.float32, copy=False), m.obs)
    encode_array(seg.actions.astype(np.float32, copy=False), m.actions)
    encode_array(seg.rewards.astype(np.float32, copy=False), m.rewards)
    encode_array(seg.successes.astype(bool, copy=False), m.successes)
    encode_array(seg.terminals.astype(bool, copy=False), m.terminals)
    if isinstance(seg.physics, RawPhysics):
        raw = seg.physics.payload
        if isinstance(raw, bytes):
            m.physics.ParseFromString(raw)
        else:
            m.physics.CopyFrom(raw)
    elif seg.physics is not None:
        p = seg.physics
        for field in ("qpos", "qvel", "mocap_pos", "mocap_quat", "body_pos", "site_pos"):
            encode_array(np.asarray(getattr(p, field), np.float64), getattr(m.physics, field))
    return m


@dataclass
class RawPhysics:
    """Physics of a segment as received, not decoded (the learner never renders): the protobuf
    sub-message itself, or its serialised bytes."""

    payload: pb.Physics | bytes

    def __reduce__(self):  # checkpoints pickle segments: store the bytes, not the message object
        p = self.payload
        return (RawPhysics, (p if isinstance(p, bytes) else p.SerializeToString(),))


def decode_segment(m: pb.Segment, run: str, obs_dim: int | None = None, act_dim: int | None = None,
                   seg_len: int | None = None, task: str | None = None, physics: bool = True) -> Segment:
    if m.run != run:
        raise BadMessage("wrong_run", f"{m.run!r}")
    if task is not None and m.task != task:
        raise BadMessage("wrong_task", f"{m.task!r}")
    if not m.actor:
        raise BadMessage("missing_field", "actor")
    acts = decode_array(m.actions, "actions", "<f4", (seg_len, act_dim))
    h = acts.shape[0]
    if h == 0:
        raise BadMessage("bad_shape", "empty segment")
    obs = decode_array(m.obs, "obs", "<f4", (h + 1, obs_dim))
    rewards = decode_array(m.rewards, "rewards", "<f4", (h,))
    succ = decode_array(m.successes, "successes", "|b1", (h,))
    term = decode_array(m.terminals, "terminals", "|b1", (h,))
    if acts.size and (acts.max() > 1.0 + 1e-6 or acts.min() < -1.0 - 1e-6):
        raise BadMessage("out_of_range", "actions outside [-1, 1]")
    phys = None
    if m.HasField("physics"):
        # Checked here either way, so a segment whose physics the labeller could not render is
        # dropped where it arrives (and counted) instead of spoiling a query later.
        if physics:
            phys = decode_physics(m.physics, h)
        else:  # the learner never renders: checked on views, then forwarded as received
            decode_physics(m.physics, h, copy=False)
            phys = RawPhysics(m.physics)
    return Segment(obs=obs, actions=acts, rewards=rewards, successes=succ, terminals=term, actor=m.actor,
                   episode=int(m.episode), t0=int(m.t0), policy_version=int(m.policy_version), physics=phys)


def decode_physics(p: pb.Physics, h: int, copy: bool = True) -> SegmentPhysics:
    """A segment's MuJoCo state (h + 1 steps), every array checked for dtype, shape and finiteness."""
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
