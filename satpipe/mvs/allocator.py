"""Give the memory that finished work freed back to the system (glibc's `malloc_trim`).

glibc keeps freed blocks for reuse. Inference allocates volumes of a different size for
every tile, source window and coarse pass, so its heaps fill with free gaps that still
count as resident memory: without trimming, the RSS of one Pléiades run crept up tile after
tile, well above what any single tile needs (docs/benchmarks.md, "## memory").
`malloc_trim(0)` returns every whole free page; the gaps stay mapped and are faulted in
again when reused. Where the C library has no `malloc_trim` (macOS, musl) this does nothing.
"""

from __future__ import annotations

import ctypes
import ctypes.util
import functools
import sys
from typing import Callable


@functools.lru_cache(maxsize=1)
def _malloc_trim() -> Callable[[int], int] | None:
    if not sys.platform.startswith("linux"):
        return None
    try:
        libc = ctypes.CDLL(ctypes.util.find_library("c") or "libc.so.6")
        trim = libc.malloc_trim
    except (OSError, AttributeError):
        return None
    trim.argtypes = [ctypes.c_size_t]
    trim.restype = ctypes.c_int
    return trim


def release_freed_memory() -> bool:
    """Return the heap's free pages to the system; False where the C library cannot."""
    trim = _malloc_trim()
    if trim is None:
        return False
    trim(0)
    return True
