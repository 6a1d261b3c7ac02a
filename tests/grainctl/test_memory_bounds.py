"""The daemon's memory between trials: the C allocator's free memory goes back to the
system after every trial, and the soak reports whether its memory levels off."""

from __future__ import annotations

import ctypes

import pytest

import grainctl.daemon as daemon_module
from bench.soak import rss_growth_halves, vm_rss_mb
from grainctl.daemon import release_free_memory

CHUNK = 64 * 1024  # below glibc's mmap threshold: served from an arena
CHUNKS = 1024  # 64 MiB


def test_growth_halves_show_a_plateau() -> None:
    # warm-up of 3 trials, then 4 trials growing 2 MB each, then 4 flat
    samples = [100.0, 110.0, 120.0, 122.0, 124.0, 126.0, 128.0, 128.0, 128.0, 128.0, 128.0]
    first, second = rss_growth_halves(samples, warmup=3)
    assert first == pytest.approx(2.0)
    assert second == pytest.approx(0.0)
    steady = [float(i) for i in range(12)]
    assert rss_growth_halves(steady, warmup=3) == (pytest.approx(1.0), pytest.approx(1.0))
    assert rss_growth_halves([1.0, 2.0, 3.0, 4.0], warmup=3) == (None, pytest.approx(1.0))


@pytest.mark.skipif(daemon_module._MALLOC_TRIM is None, reason="not glibc: no malloc_trim")
def test_release_free_memory_returns_what_free_kept() -> None:
    libc = ctypes.CDLL(None)
    libc.malloc.restype = ctypes.c_void_p
    libc.malloc.argtypes = [ctypes.c_size_t]
    libc.free.argtypes = [ctypes.c_void_p]
    blocks = [libc.malloc(CHUNK) for _ in range(CHUNKS)]
    assert all(blocks)
    # above the freed blocks, so that the arena's top cannot shrink over them
    pin = libc.malloc(CHUNK)
    try:
        for b in blocks:
            ctypes.memset(b, 1, CHUNK)
        for b in blocks:
            libc.free(b)
        kept = vm_rss_mb()
        assert release_free_memory()
        released = kept - vm_rss_mb()
    finally:
        libc.free(pin)
    assert released >= 0.75 * CHUNK * CHUNKS / 2**20, f"released {released:.1f} MB"
