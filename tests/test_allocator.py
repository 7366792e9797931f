"""release_freed_memory gives the free gaps of a fragmented heap back to the system;
hold_freed_memory keeps freed blocks for reuse by any thread, so that memory asked for again needs
no fresh pages."""

import subprocess
import sys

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


# Run in a fresh process (the settings are process-wide): hold_freed_memory, then `once`
# allocates, writes and frees a 24 MiB block; `faults` counts the process's page faults.
_PREAMBLE = """
import ctypes, resource, threading
from satpipe.mvs.allocator import hold_freed_memory
libc = ctypes.CDLL("libc.so.6")
libc.malloc.restype, libc.malloc.argtypes, libc.free.argtypes = ctypes.c_void_p, [ctypes.c_size_t], [ctypes.c_void_p]
held = hold_freed_memory()
def once():
    p = libc.malloc(24 << 20)
    ctypes.memset(p, 1, 24 << 20)
    libc.free(p)
def faults():
    return resource.getrusage(resource.RUSAGE_SELF).ru_minflt
once()
"""

# faults of ten more rounds in the same thread
_REUSE = _PREAMBLE + """
start = faults()
for _ in range(10):
    once()
print(held, faults() - start)
"""

# faults of another thread's first round
_SHARED = _PREAMBLE + """
counts = []
def other():
    start = faults()
    once()
    counts.append(faults() - start)
t = threading.Thread(target=other)
t.start()
t.join()
print(held, counts[0])
"""


def _faults(script: str) -> tuple[bool, int]:
    out = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True, check=True)
    held, faults = out.stdout.split()
    return held == "True", int(faults)


@pytest.mark.parametrize("script", [_REUSE, _SHARED], ids=["same thread", "another thread"])
def test_held_memory_is_reused_without_fresh_pages(script):
    if not sys.platform.startswith("linux") or not release_freed_memory():
        pytest.skip("not glibc")
    held, faults = _faults(script)
    assert held
    # with glibc's defaults the block is mapped afresh (6144 faults seen): in the same thread
    # at least once more, in another thread in a heap of its own
    assert faults < 100, faults
