"""The C allocator's thresholds for a run of the command line (glibc only).

The fusion stages allocate and free many numpy arrays of 0.1-2 MB a second (the multi-view search's samples, the
cost volumes). glibc hands such sizes to ``mmap`` or trims them off the heap as soon as they are freed, so each new
array is faulted in again page by page: on the 2-core machines of docs/architecture.md ("Speed") that was a fifth of
the multi-view stage's time. :func:`keep_freed_memory` raises both thresholds once, at the start of a command, as the
``MALLOC_MMAP_THRESHOLD_`` / ``MALLOC_TRIM_THRESHOLD_`` environment variables would; a user's own settings of those
variables win. The library itself (``import seqplanes``) never calls it.
"""

from __future__ import annotations

import ctypes
import os
import sys

MMAP_THRESHOLD = 32 * 2**20  # blocks below this come from the heap (glibc's own dynamic limit reaches the same)
TRIM_THRESHOLD = 128 * 2**20  # free memory at the heap's top kept for reuse, at most
_M_TRIM_THRESHOLD, _M_MMAP_THRESHOLD = -1, -3  # mallopt's parameters (malloc.h)


def keep_freed_memory() -> bool:
    """Set the thresholds where the C library is glibc and the user set neither variable; ``True`` when set."""
    if not sys.platform.startswith("linux") or any(
            name in os.environ for name in ("MALLOC_MMAP_THRESHOLD_", "MALLOC_TRIM_THRESHOLD_")):
        return False
    try:
        mallopt = ctypes.CDLL(None).mallopt  # glibc's; musl and others have none
    except (OSError, AttributeError):
        return False
    mallopt.argtypes, mallopt.restype = [ctypes.c_int, ctypes.c_int], ctypes.c_int
    return bool(mallopt(_M_MMAP_THRESHOLD, MMAP_THRESHOLD)) and bool(mallopt(_M_TRIM_THRESHOLD, TRIM_THRESHOLD))
