"""The process's resident memory, and handing freed heap memory back to the OS (glibc's malloc_trim).

A long-lived service that receives payloads of very different sizes (episodes of a few kB next to
refused ones of over 1 MiB) leaves glibc's allocator holding memory that was freed: measured in the
planner under 180,000 junk puts, the bytes in use stayed at ~120 MiB while the heap the allocator
held went from 126 to 187-344 MiB and RSS from 330 to 411-569 MiB; one malloc_trim(0) took RSS
from 498 to 364 MiB (docs/results.md, Hostile input). Calling it now and then is the
remedy Dask's documentation gives for the same symptom ("memory not released back to the OS").
"""

from __future__ import annotations

import ctypes
import os


def _find_malloc_trim():
    try:
        fn = ctypes.CDLL(None).malloc_trim  # the process's own C library: glibc, where there is one
    except (OSError, AttributeError):  # musl, macOS: no malloc_trim, nothing to do
        return None
    fn.argtypes = [ctypes.c_size_t]
    fn.restype = ctypes.c_int
    return fn


_MALLOC_TRIM = _find_malloc_trim()


def can_trim_heap() -> bool:
    return _MALLOC_TRIM is not None


def trim_heap() -> bool:
    """malloc_trim(0): returns the heap's free pages to the OS. True if it released any."""
    return bool(_MALLOC_TRIM(0)) if _MALLOC_TRIM is not None else False


def rss_mib() -> float | None:
    """This process's resident set size in MiB (Linux /proc; None elsewhere)."""
    try:
        with open("/proc/self/statm") as f:
            return int(f.read().split()[1]) * os.sysconf("SC_PAGE_SIZE") / 2**20
    except (OSError, ValueError, IndexError):
        return None
