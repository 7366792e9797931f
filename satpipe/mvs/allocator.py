"""How inference's freed memory is kept for reuse and given back (glibc's `mallopt`, `malloc_trim`).

Every tile allocates the same volumes again. Memory given back to the system and asked for
again comes back as fresh pages, which the kernel faults in and zeroes: with glibc's
defaults (and a trim after every tile) that was 13 % of the CPU time of a 4096² view, in
the kernel. `hold_freed_memory` keeps freed blocks of up to 32 MiB in the heap for the next
tile (larger ones are still mapped afresh), in one heap that every thread draws from, so
tiles side by side reuse each other's blocks; `release_freed_memory` (`malloc_trim(0)`) gives
every whole free page back when a view or a stage is done. Between the two, the RSS stays at
the peak of the tiles in flight, which the memory check plans for anyway; without the final
trim the heaps would keep the gaps that tiles, source windows and coarse passes of different
sizes leave, and the RSS of a long run would creep up (docs/benchmarks.md, "## memory").
Where the C library is not glibc (macOS, musl) both do nothing.
"""

from __future__ import annotations

import ctypes
import ctypes.util
import functools
import sys
from typing import Callable


#: mallopt parameters (malloc.h)
_M_TRIM_THRESHOLD, _M_TOP_PAD, _M_MMAP_THRESHOLD, _M_ARENA_MAX = -1, -2, -3, -8


@functools.lru_cache(maxsize=1)
def _libc():
    if not sys.platform.startswith("linux"):
        return None
    try:
        return ctypes.CDLL(ctypes.util.find_library("c") or "libc.so.6")
    except OSError:
        return None


def _function(name: str, argtypes: list) -> Callable | None:
    libc = _libc()
    fn = getattr(libc, name, None) if libc is not None else None
    if fn is not None:
        fn.argtypes, fn.restype = argtypes, ctypes.c_int
    return fn


def _malloc_trim() -> Callable[[int], int] | None:
    return _function("malloc_trim", [ctypes.c_size_t])


def share_one_heap() -> bool:
    """Let every thread started from now on allocate from one heap (glibc's M_ARENA_MAX = 1).

    glibc gives threads heaps of their own (up to 8 per core) and, once the limit is
    reached, hands new threads the heaps already made; call it before any thread allocates
    (satpipe's CLI does, first) so that inference's tile workers, started per view, reuse
    each other's freed blocks. False where the C library cannot.
    """
    mallopt = _function("mallopt", [ctypes.c_int, ctypes.c_int])
    return mallopt is not None and mallopt(_M_ARENA_MAX, 1) == 1


def hold_freed_memory() -> bool:
    """Keep freed blocks up to 32 MiB in the heap, and up to 1 GiB free at its top, for reuse by any thread.

    Threads started from then on share one heap (`share_one_heap`): tiles inferred side by
    side then reuse each other's freed blocks, where each thread's heap would keep its own
    high-water mark. Process-wide and fixed from then on (glibc's own thresholds adapt to
    what was freed last). False where the C library cannot.
    """
    mallopt = _function("mallopt", [ctypes.c_int, ctypes.c_int])
    if mallopt is None:
        return False
    settings = ((_M_MMAP_THRESHOLD, 32 << 20), (_M_TRIM_THRESHOLD, 1 << 30), (_M_TOP_PAD, 64 << 20))
    return all(mallopt(param, value) == 1 for param, value in settings) and share_one_heap()


def release_freed_memory() -> bool:
    """Return the heap's free pages to the system; False where the C library cannot."""
    trim = _malloc_trim()
    if trim is None:
        return False
    trim(0)
    return True
