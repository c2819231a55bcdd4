"""Giving freed memory back to the operating system during long runs.

glibc's allocator keeps the pages of freed blocks in its heaps: a long tracking run's resident size then
follows the largest working set it has met (the frame with the most cars) and not what it holds now.
``malloc_trim(0)`` returns those pages; long-running workers elsewhere do the same (e.g. Dask's memory
trimming). Elsewhere than glibc this is a no-op.
"""

from __future__ import annotations

import ctypes
import ctypes.util
import functools


@functools.cache
def _malloc_trim():
    name = ctypes.util.find_library("c")
    try:
        fn = ctypes.CDLL(name).malloc_trim if name else None
    except (OSError, AttributeError):  # not glibc
        return None
    if fn is not None:
        fn.argtypes, fn.restype = [ctypes.c_size_t], ctypes.c_int
    return fn


def release_freed_memory() -> bool:
    """Return the allocator's freed pages to the OS; True if it could (glibc)."""
    fn = _malloc_trim()
    return bool(fn is not None and fn(0) >= 0)
