"""Give the C heap's free pages back to the operating system.

glibc keeps memory that C and C++ code freed (GTSAM's Bayes trees, SciPy's k-d
trees, NumPy temporaries) in its arenas for reuse, and returns it on its own only
from the top of the main heap. After a cluster's pose graph shrinks (its older
segments frozen) the server's resident memory would stay at its peak: in the
soak, 125 MB of free heap stayed resident for good. ``malloc_trim(0)`` releases
every whole free page of every arena (2-11 ms per update in the soak).
"""

from __future__ import annotations

import ctypes
import ctypes.util

__all__ = ["release_free_heap"]

_trim = None
try:
    _libc = ctypes.CDLL(ctypes.util.find_library("c") or "libc.so.6")
    _trim = _libc.malloc_trim  # glibc only
    _trim.argtypes = [ctypes.c_size_t]
    _trim.restype = ctypes.c_int
except (OSError, AttributeError):  # another C library (musl, macOS): nothing to do
    _trim = None


def release_free_heap() -> bool:
    """Return the heap's free pages to the OS; False where the C library cannot."""
    if _trim is None:
        return False
    _trim(0)
    return True
