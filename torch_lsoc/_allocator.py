"""Keeping freed memory in the process, so that large temporaries are not faulted in on every pass.

glibc's ``malloc`` serves an allocation above its mmap threshold (dynamic, at most 32 MB) with a
fresh ``mmap`` and returns it to the system when freed; it also trims the top of its heap once
more than twice that threshold is free there. A solver or a training step that allocates and frees
the same multi-MB temporaries every pass then pays a page fault per 4 kB page on every pass, in
the kernel: on a learned value's training step (docs/learned_experiment.md) 22 000–29 000 minor
faults a step and a sixth of its time. :func:`keep_freed_memory` raises both thresholds, so that
freed memory stays in the heap and is reused. It changes how the whole process allocates, so the
library never calls it on its own: the command-line entry points call it at start, and a user's
script may.
"""

from __future__ import annotations

import ctypes
import ctypes.util
import sys

# mallopt's parameter numbers (malloc.h).
_M_TRIM_THRESHOLD, _M_MMAP_THRESHOLD = -1, -3
# Allocations up to this size come from the heap (larger ones, rare, are still mapped and unmapped).
MMAP_THRESHOLD = 1 << 30
# Free memory kept at the top of the heap: mallopt takes a C int, and this is its largest value.
TRIM_THRESHOLD = (1 << 31) - 1


def keep_freed_memory() -> bool:
    """Tell glibc's ``malloc`` to keep freed memory for reuse (allocations up to
    :data:`MMAP_THRESHOLD` from the heap, up to :data:`TRIM_THRESHOLD` of it kept free).

    Returns ``True`` where it applied (Linux with glibc), ``False`` elsewhere, where nothing
    changes. The process's resident memory then stays near its peak after a large computation
    instead of falling back; the peak itself is that of the default allocator.
    """
    if not sys.platform.startswith("linux"):
        return False
    try:
        libc = ctypes.CDLL(ctypes.util.find_library("c") or "libc.so.6")
        mallopt = libc.mallopt
    except (OSError, AttributeError):  # another C library (musl has no mallopt)
        return False
    mallopt.argtypes, mallopt.restype = (ctypes.c_int, ctypes.c_int), ctypes.c_int
    # Both or neither: setting one threshold switches off glibc's dynamic adjustment of the other,
    # and a raised trim threshold alone makes every large temporary a fresh mapping again.
    return bool(mallopt(_M_MMAP_THRESHOLD, MMAP_THRESHOLD)) and bool(mallopt(_M_TRIM_THRESHOLD, TRIM_THRESHOLD))
