"""glibc heap settings for a process that runs forwards back to back (the node, the tools).

Each forward allocates and frees the same few dozen tensors of 1-30 MB. glibc serves blocks
above its mmap threshold (128 KB at start, raised adaptively) with fresh mappings and returns
them on free, so every forward faults its pages in again and the kernel zeroes them: 11 % of a
512x736 two-view forward's CPU samples were in the kernel (perf, build VM). Serving blocks up to
32 MB from the heap and keeping up to 256 MB of freed heap memory lets the next forward reuse
the pages: measured 3-7 % off a forward at 512x640 / 512x736 (docs/benchmarks.md). Resident
memory then stays near the forward's peak between frames, which the memory budget already
allows for.

Process-wide, so only the programs that own the process call it (``zipmvs-node`` and the
inference tools), never the library on import.
"""
from __future__ import annotations

import ctypes
import ctypes.util
import logging

LOG = logging.getLogger(__name__)

# glibc <malloc.h>
M_TRIM_THRESHOLD = -1
M_MMAP_THRESHOLD = -3
#: Blocks up to this size come from the heap (glibc's upper limit for the setting on 64-bit).
MMAP_THRESHOLD_BYTES = 32 * 1024 * 1024
#: Freed memory kept at the top of the heap before it is returned to the system.
TRIM_THRESHOLD_BYTES = 256 * 1024 * 1024


def retain_freed_memory() -> bool:
    """Apply the settings above through ``mallopt``; False (nothing changed) where the C library
    has no ``mallopt`` (not glibc) or refuses a value."""
    name = ctypes.util.find_library("c")
    try:
        libc = ctypes.CDLL(name)
        mallopt = libc.mallopt
    except (OSError, AttributeError, TypeError):
        LOG.debug("no mallopt in this C library (%s); heap settings unchanged", name)
        return False
    mallopt.argtypes = (ctypes.c_int, ctypes.c_int)
    mallopt.restype = ctypes.c_int
    ok = mallopt(M_MMAP_THRESHOLD, MMAP_THRESHOLD_BYTES) == 1 and mallopt(M_TRIM_THRESHOLD, TRIM_THRESHOLD_BYTES) == 1
    if not ok:
        LOG.debug("mallopt refused the heap settings; glibc defaults stay")
    return ok
