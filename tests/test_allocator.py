"""release_freed_memory gives the free gaps of a fragmented heap back to the system."""

import psutil
import pytest

from satpipe.mvs.allocator import release_freed_memory


def test_free_gaps_inside_the_heap_stop_counting_as_resident():
    if not release_freed_memory():
        pytest.skip("this C library has no malloc_trim")
    blocks = [bytearray(100_000) for _ in range(2000)]  # 200 MB of heap blocks (below the mmap threshold)
    kept = blocks[9::10]  # every tenth stays allocated, so the heap cannot simply shrink from its top
    del blocks
    before = psutil.Process().memory_info().rss
    assert release_freed_memory()
    after = psutil.Process().memory_info().rss
    assert before - after > 100 * 2**20, f"only {(before - after) / 2**20:.0f} MiB returned"
    assert len(kept) == 200
