"""services.heap.keep_freed_heap: glibc's malloc thresholds fixed where glibc is the allocator,
a harmless no-op elsewhere."""

import platform

import pytest

from services.heap import keep_freed_heap


@pytest.mark.skipif(platform.libc_ver()[0] != "glibc", reason="mallopt is glibc's")
def test_keep_freed_heap_applies_on_glibc_and_can_be_called_again():
    assert keep_freed_heap() is True
    assert keep_freed_heap(1 << 20, 64 << 20) is True  # each service may call it; the last call wins
    assert keep_freed_heap() is True


def test_keep_freed_heap_refuses_nothing_it_cannot_apply(monkeypatch):
    import ctypes.util

    monkeypatch.setattr(ctypes.util, "find_library", lambda name: None)  # no C library found
    assert keep_freed_heap() is False
