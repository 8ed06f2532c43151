"""release_free_heap gives free pages in the middle of the C heap back to the OS."""

from __future__ import annotations

import ctypes
import ctypes.util
from pathlib import Path

from automerge_core.heap import release_free_heap


def _rss_anon_mb() -> float:
    line = next(x for x in Path("/proc/self/status").read_text().splitlines() if x.startswith("RssAnon:"))
    return int(line.split()[1]) / 1024


def test_release_free_heap_returns_fragmented_free_pages():
    libc = ctypes.CDLL(ctypes.util.find_library("c") or "libc.so.6")
    libc.malloc.restype = ctypes.c_void_p
    libc.malloc.argtypes = [ctypes.c_size_t]
    libc.free.argtypes = [ctypes.c_void_p]
    libc.memset.argtypes = [ctypes.c_void_p, ctypes.c_int, ctypes.c_size_t]
    # 120 MB in 1 kB blocks (below the mmap threshold: heap), touched; keeping every 64th
    # pins the heap's top, so glibc's own trimming cannot return the freed ones
    blocks = [libc.malloc(1024) for _ in range(120_000)]
    for b in blocks:
        libc.memset(b, 1, 1024)
    kept = blocks[::64]
    for k, b in enumerate(blocks):
        if k % 64:
            libc.free(b)
    before = _rss_anon_mb()
    assert release_free_heap()
    after = _rss_anon_mb()
    for b in kept:
        libc.free(b)
    assert before - after > 60, (before, after)
