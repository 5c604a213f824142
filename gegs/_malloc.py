"""Keep freed memory in the process for the next tensor instead of handing it back to the kernel.

glibc serves an allocation above its mmap threshold (128 KiB at start, raised dynamically up to 32 MiB)
with a fresh ``mmap`` and unmaps it on free, and trims the heap's top once more than twice that is
free; the next allocation of that size then page-faults every page again. The learned matcher's K x K
embeddings are such allocations (K = 550 superpoints: 19 MB each, ~20 a cloud), so a registration paid
for zero-filling the same memory over and over: measured on the demo pair (2 cores, 3 processes each),
matching 0.32 -> 0.28 s in a process's first run and 0.27 -> 0.23 s in its second, ``total`` 0.76 ->
0.72 s warm (issue #22). Fixed thresholds (64 MiB for mmap, 512 MiB of free heap kept) stop that; at
most 512 MiB of freed memory stays resident between registrations.

Applied by GeGS's own processes only (the ``gegs`` command, the app server, the benchmark workers):
a library imported into someone else's process does not change its allocator. ``GEGS_MALLOC=default``
turns it off. A no-op where the C library is not glibc.
"""

from __future__ import annotations

import ctypes
import ctypes.util
import os
import sys

M_TRIM_THRESHOLD, M_MMAP_THRESHOLD = -1, -3  # glibc's mallopt parameters (malloc.h)
MMAP_THRESHOLD = 64 << 20
TRIM_THRESHOLD = 512 << 20

_done = False


def tune_allocator() -> bool:
    """Set the thresholds once per process; True when they were set (glibc, not turned off)."""
    global _done
    if _done:
        return True
    if os.environ.get("GEGS_MALLOC", "").lower() == "default" or not sys.platform.startswith("linux"):
        return False
    try:
        libc = ctypes.CDLL(ctypes.util.find_library("c") or "libc.so.6")
        mallopt = libc.mallopt
    except (OSError, AttributeError):  # musl, or no libc to be found: leave the allocator as it is
        return False
    mallopt.argtypes, mallopt.restype = (ctypes.c_int, ctypes.c_int), ctypes.c_int
    _done = bool(mallopt(M_MMAP_THRESHOLD, MMAP_THRESHOLD)) and bool(mallopt(M_TRIM_THRESHOLD, TRIM_THRESHOLD))
    return _done
