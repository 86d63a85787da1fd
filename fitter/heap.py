"""Keep freed memory in the process while fitting (glibc only).

The fit allocates large temporaries on every iteration: splats over N texels × 4096
disk cells, stencils over 4 × Q × N samples, tens of MB each. By default glibc maps
each block above its mmap threshold freshly from the kernel and unmaps it on free,
so every iteration page-faults its memory in again. In ``benchmarks/bench_fit.py``
(2048 texels × 400 lights) that was a third of the fit's time, spent as system time.
Raising the mmap threshold and never trimming the heap keeps those blocks for reuse:
65.7 instead of 46.8 texels/s, for about 5 % more peak resident memory. The setting
belongs to one process: the Dask workers of :mod:`fitter.engine` (``--jobs``,
``--scheduler``) apply it in every chunk they run, whatever the sending process does
(their nannies' ``MALLOC_TRIM_THRESHOLD_`` would otherwise halve their speed).
"""
from __future__ import annotations

import ctypes
import ctypes.util
import sys

_M_TRIM_THRESHOLD, _M_MMAP_THRESHOLD = -1, -3   # glibc's mallopt parameters (malloc.h)
#: Blocks up to this size come from the heap, not from a fresh mapping.
MMAP_THRESHOLD = 1 << 30
_kept = False


def keep_freed_memory() -> bool:
    """Tell glibc's malloc to serve large blocks from the heap and not to return freed
    memory to the kernel; True if it was applied (Linux with glibc), else a no-op."""
    if not sys.platform.startswith("linux"):
        return False
    try:
        libc = ctypes.CDLL(ctypes.util.find_library("c") or "libc.so.6")
        mallopt = libc.mallopt
    except (OSError, AttributeError):          # musl and others have no mallopt
        return False
    mallopt.argtypes, mallopt.restype = (ctypes.c_int, ctypes.c_int), ctypes.c_int
    global _kept
    _kept = bool(mallopt(_M_MMAP_THRESHOLD, MMAP_THRESHOLD)) and bool(mallopt(_M_TRIM_THRESHOLD, 2**31 - 1))
    return _kept


def is_kept() -> bool:
    """Whether :func:`keep_freed_memory` has been applied in this process."""
    return _kept
