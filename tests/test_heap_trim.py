"""hp_common.memory: the planner hands memory freed in the heap back to the OS (glibc malloc_trim)."""

import pytest

from hp_common.memory import can_trim_heap, rss_mib, trim_heap


@pytest.mark.skipif(not can_trim_heap(), reason="no glibc malloc_trim here")
def test_trimming_returns_freed_heap_memory_that_malloc_keeps():
    # 800 blocks of 100 kB (under glibc's mmap threshold, so they come from the heap), then every other one
    # freed: 40 MB free in holes between blocks still in use, which malloc does not give back by itself (its
    # own trimming only cuts the top of the heap) and which a trim must.
    trim_heap()
    before = rss_mib()
    blocks = [bytearray(100_000) for _ in range(800)]
    del blocks[::2]
    kept = rss_mib()
    assert kept - before > 70, (before, kept)  # 80 MB touched, 40 MB of it freed and still resident
    assert trim_heap()
    assert rss_mib() < kept - 30, (before, kept, rss_mib())
    del blocks  # the 400 blocks in use stayed alive until here: the trim gave back only the holes between them
