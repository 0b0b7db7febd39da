"""Process-level malloc tuning for the processes that decode segment streams.

glibc serves allocations above its mmap threshold (128 kB, raised dynamically) with fresh mmaps and
returns heap space above its trim threshold to the kernel, so a process that keeps allocating and
freeing blocks of a few hundred kB touches fresh pages each time: the learner's batched segment
check (``decode_segments``) joined ~140 kB blocks and spent more on those page faults than it
saved, 43-67 us a segment instead of 15 in ``bench/transport.py``. Fixed thresholds keep such
blocks in the heap and the freed heap mapped.
"""

from __future__ import annotations

import ctypes
import ctypes.util

_M_TRIM_THRESHOLD, _M_MMAP_THRESHOLD = -1, -3  # glibc's mallopt parameters (malloc.h)


def keep_freed_heap(mmap_threshold: int = 4 << 20, trim_threshold: int = 256 << 20) -> bool:
    """Serve allocations below ``mmap_threshold`` from the heap and keep up to ``trim_threshold``
    of freed heap mapped. True where it applied (glibc); elsewhere (musl, macOS) a no-op."""
    name = ctypes.util.find_library("c")
    if name is None:
        return False
    try:
        mallopt = ctypes.CDLL(name).mallopt
    except (OSError, AttributeError):  # not glibc: no mallopt
        return False
    mallopt.argtypes, mallopt.restype = [ctypes.c_int, ctypes.c_int], ctypes.c_int
    return bool(mallopt(_M_MMAP_THRESHOLD, mmap_threshold)) and bool(mallopt(_M_TRIM_THRESHOLD, trim_threshold))
