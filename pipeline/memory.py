"""Memory freed by one stage given back to the system before the next allocates its own.

The stages allocate and free many image-sized maps and row blocks. glibc's allocator keeps
freed blocks below its mmap threshold (which grows with the largest block freed, up to 32 MB)
in its heaps for reuse, so a process's resident memory stays above what it holds; before the
gather of a 12 MP composite that is about 80 MB of a 1.64 GB peak. :func:`return_freed_memory`
hands it back (``malloc_trim(0)``: a walk over the free lists, milliseconds; the values of no
array change).
"""

from __future__ import annotations

import ctypes
import ctypes.util
import functools

__all__ = ["TRIM_MIN_BYTES", "return_freed_memory"]

#: Stacks from which a composite hands the freed memory back before its gather: below this
#: the allocator holds a few MB free, and the walk (about a millisecond) and the page faults
#: of the allocations after it cost more than it returns.
TRIM_MIN_BYTES = 64 << 20


@functools.cache
def _malloc_trim():
    """glibc's ``malloc_trim``, or None where the C library has none (macOS, musl)."""
    try:
        libc = ctypes.CDLL(ctypes.util.find_library("c") or None)
        trim = libc.malloc_trim
    except (OSError, AttributeError, TypeError):
        return None
    trim.argtypes = [ctypes.c_size_t]
    trim.restype = ctypes.c_int
    return trim


def return_freed_memory() -> bool:
    """Give the memory the C allocator holds free back to the system; False where that is not
    possible (no glibc)."""
    trim = _malloc_trim()
    if trim is None:
        return False
    trim(0)
    return True
