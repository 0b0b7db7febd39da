"""An actor's segments as wire bytes, straight from its recorders' buffers.

Encoding a segment through protobuf's Python objects cost an actor about 14 µs (a Segment from the
recorder's rows, physics split into its fields, each block joined and set, the message serialised):
on the transport benchmark that is the publisher's share of the gap to raw Zenoh. The compiled
writer (`native/segment_write.c`) writes the same bytes from the recorder's arrays in one call; its
pointers are gathered once per recorder (the recorder reuses its buffers), so a segment costs a
ctypes call and one copy out. Where it cannot be built, or for a value it does not take, the
protobuf path writes the segment: the bytes are the same either way (tests/test_segment_write.py).
"""

from __future__ import annotations

import ctypes
import functools
from pathlib import Path

import numpy as np

from services.bus.codec import encode_segment
from trend_core import native_build
from trend_core.segments import SegmentRecorder

_SOURCE = Path(__file__).parent / "native" / "segment_write.c"
_u8p, _f32p, _f64p, _i64, _u64 = (ctypes.POINTER(ctypes.c_uint8), ctypes.POINTER(ctypes.c_float),
                                  ctypes.POINTER(ctypes.c_double), ctypes.c_int64, ctypes.c_uint64)


class _Source(ctypes.Structure):
    """struct trend_segment_src of native/segment_write.c."""

    _fields_ = [("run", ctypes.c_char_p), ("actor", ctypes.c_char_p), ("task", ctypes.c_char_p),
                ("run_len", _i64), ("actor_len", _i64), ("task_len", _i64),
                ("episode", _u64), ("t0", _u64), ("policy_version", _u64), ("seq", _u64), ("episode_end", _u64),
                ("h", _i64), ("od", _i64), ("ad", _i64),
                ("obs", ctypes.c_void_p), ("act", ctypes.c_void_p), ("rew", ctypes.c_void_p),
                ("succ", ctypes.c_void_p), ("term", ctypes.c_void_p),
                ("state", ctypes.c_void_p), ("state_stride", _i64), ("nq", _i64), ("nv", _i64), ("nmocap", _i64),
                ("body", ctypes.c_void_p), ("site", ctypes.c_void_p), ("nbody", _i64), ("nsite", _i64)]


@functools.cache
def native_writer() -> tuple[ctypes._CFuncPtr | None, str]:
    """(the compiled segment writer, "") or (None, why it is not available). Once per process."""
    # a _Source passes by reference
    return native_build.load(_SOURCE, "trend_write_segment", ctypes.c_int64,
                             [ctypes.POINTER(_Source), ctypes.c_void_p, ctypes.c_int64], little_endian=True)


def resolve_segment_write(setting: str) -> bool:
    """``actor.segment_write`` as whether the compiled writer is used (``native_build.resolve``)."""
    return native_build.resolve(setting, "python", native_writer, "actor.segment_write", "the segment writer",
                                "segments are encoded through protobuf")


def _addr(a: np.ndarray) -> int:
    return a.__array_interface__["data"][0]


def _c_contiguous(*arrays: np.ndarray | None) -> bool:
    return all(a is None or a.flags.c_contiguous for a in arrays)


class SegmentWriter:
    """Serialises the segment a :class:`SegmentRecorder` holds for one actor (``run``, ``actor``,
    ``task`` fixed): ``write`` gives exactly ``encode_segment(rec.emit(...), ...).SerializeToString()``."""

    def __init__(self, run: str, actor: str, task: str, native: bool = True):
        self.run, self.actor, self.task = run, actor, task
        self._fn = native_writer()[0] if native else None
        self._names = (run.encode(), actor.encode(), task.encode())  # what the struct points into
        # per recorder (by id; the entry holds the recorder, so the id is not reused while cached):
        # the struct, the buffers it points at, and the placement arrays whose pointers it holds
        self._sources: dict[int, list] = {}
        self._grow(1 << 16)

    @property
    def native(self) -> bool:
        return self._fn is not None

    def write(self, rec: SegmentRecorder, episode: int, policy_version: int, seq: int,
              episode_end: bool = False) -> bytes:
        counters = episode | policy_version | seq | rec.t0
        # ctypes would wrap a negative or too wide counter silently: those go to protobuf, which raises
        if self._fn is not None and rec.n > 0 and counters >= 0 and not counters >> 64:
            entry = self._entry(rec)
            if entry is not None and (not rec.with_physics or self._placed(entry, rec.placement)):
                src = entry[1]
                src.h, src.t0, src.episode, src.policy_version, src.seq = rec.n, rec.t0, episode, policy_version, seq
                src.episode_end = bool(episode_end)
                src.state = entry[3] if rec.with_physics else None
                n = self._fn(src, self._out_addr, len(self._out))
                if n < 0:  # the buffer is too small for this segment: grow it once and write again
                    self._grow(-n)
                    n = self._fn(src, self._out_addr, len(self._out))
                if n > 0:  # else a value the writer does not take (a uint32 past 2^32): protobuf says why
                    return self._out[:n].tobytes()
        return self._protobuf(rec, episode, policy_version, seq, episode_end)

    def _grow(self, size: int) -> None:
        self._out = np.empty(size, np.uint8)  # grown to the largest segment written
        self._out_addr = _addr(self._out)

    def _protobuf(self, rec, episode, policy_version, seq, episode_end) -> bytes:
        seg = rec.emit(self.actor, episode, policy_version)
        return encode_segment(seg, self.run, self.task, seq, episode_end).SerializeToString()

    def _entry(self, rec: SegmentRecorder) -> list | None:
        """[rec, the struct pointing at its buffers, those buffers, the state rows' address, the
        placement arrays pointed at]: built once per recorder and buffer set; None where the buffers are not
        the plain arrays the writer reads."""
        entry = self._sources.get(id(rec))
        if entry is not None and entry[0] is rec:
            obs, acts, rews, succ, state = entry[2]
            if obs is rec.obs and acts is rec.actions and rews is rec.rewards and succ is rec.successes \
                    and state is rec.state:
                return entry
        arrays = obs, acts, rews, succ, state = rec.obs, rec.actions, rec.rewards, rec.successes, rec.state
        if obs is None or acts is None or not _c_contiguous(*arrays):
            return None
        if (obs.dtype, acts.dtype, rews.dtype, succ.dtype) != (np.float32, np.float32, np.float32, np.bool_):
            return None
        if state is not None and (state.dtype != np.float64 or state.shape[1] != sum(rec.layout) + 6 * rec.layout[2]):
            return None
        (run, run_len), (actor, actor_len), (task, task_len) = ((b, len(b)) for b in self._names)
        src = _Source(run=run, actor=actor, task=task, run_len=run_len, actor_len=actor_len, task_len=task_len,
                      od=obs.shape[1], ad=acts.shape[1], obs=_addr(obs), act=_addr(acts), rew=_addr(rews),
                      succ=_addr(succ), term=None)
        rows = None
        if state is not None:
            nq, nv, nm = rec.layout
            rows, src.state_stride, src.nq, src.nv, src.nmocap = _addr(state), state.shape[1], nq, nv, nm
        if len(self._sources) >= 64:  # recorders come and go (one per env, or per episode): keep the recent
            self._sources.clear()
        entry = self._sources[id(rec)] = [rec, src, arrays, rows, None]
        return entry

    @staticmethod
    def _placed(entry: list, placement) -> bool:
        """Points the struct at this placement's arrays (once per placement); False where they are not
        float64 C arrays of 3 columns."""
        body, site = placement.body_pos, placement.site_pos
        held = entry[4]
        if held is not None and held[0] is body and held[1] is site:
            return True
        if not (_c_contiguous(body, site) and body.dtype == site.dtype == np.float64
                and body.shape[1:] == site.shape[1:] == (3,)):
            return False
        src = entry[1]
        src.body, src.site, src.nbody, src.nsite = _addr(body), _addr(site), len(body), len(site)
        entry[4] = (body, site)  # held here, so the addresses stay valid
        return True
