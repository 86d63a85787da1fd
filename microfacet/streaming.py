"""Passes over .npy memory maps whose resident memory stays at one chunk.

Reading or writing rows of a memory-mapped array maps their pages into the process, and
they stay mapped (and count in its resident set, ``ru_maxrss``) until the kernel needs
the memory: one pass over an 800 × 800-texel table map (7.9 GB) ends with 7.9 GB
resident. :func:`release` tells the kernel that the process is done with the rows of a
view (``madvise(MADV_DONTNEED)``): they leave the resident set but stay in the page
cache, pages written through the map stay dirty there and reach the file as usual, and a
later access maps them in again. :func:`read_rows` copies a chunk out of a map and releases it.

Arrays that are not memory maps are left alone, and so are copy-on-write maps (mode
``"c"``), whose private changes ``MADV_DONTNEED`` would discard; so is every array where
the platform has no ``madvise``.

    for a, b in chunks:
        x = read_rows(tables, a, b, np.float32)     # a copy; the map's pages let go
        out[a:b] = f(x)
        release(out[a:b])
"""
from __future__ import annotations

import mmap
from pathlib import Path

import numpy as np


def _mapping_of(view):
    """The ``mmap.mmap`` under ``view`` and the mode of its ``np.memmap`` (None, None
    where ``view`` is not a view of a memory map)."""
    base, mode = view, None
    while isinstance(base, np.ndarray):
        if isinstance(base, np.memmap) and mode is None:
            mode = base.mode
        base = base.base
    return (base, mode) if isinstance(base, mmap.mmap) else (None, None)


def _byte_bounds(view):
    """Lowest and one-past-highest address of the bytes of ``view``."""
    lo = hi = view.__array_interface__["data"][0]
    for n, s in zip(view.shape, view.strides):
        if n == 0:
            return lo, lo
        lo += min(0, s * (n - 1))
        hi += max(0, s * (n - 1))
    return lo, hi + view.itemsize


def release(view) -> None:
    """Drop the pages of ``view`` (a view of a memory-mapped array) from this process's
    resident set; their data stays in the page cache and the file (see the module
    docstring). A no-op for anything else.

    Parameters
    ----------
    view : array_like
        Typically ``array[a:b]`` of an ``np.memmap`` (or of ``np.asarray`` of one).
    """
    mm, mode = _mapping_of(view) if isinstance(view, np.ndarray) else (None, None)
    if mm is None or mode == "c" or not hasattr(mm, "madvise") or view.size == 0:
        return
    lo, hi = _byte_bounds(view)
    start = np.frombuffer(mm, np.uint8).__array_interface__["data"][0]
    first = (lo - start) // mmap.PAGESIZE * mmap.PAGESIZE
    stop = min(hi - start, len(mm))
    if stop > first:
        mm.madvise(mmap.MADV_DONTNEED, first, stop - first)


def read_rows(array, a: int, b: int, dtype=None, copy: bool = False) -> np.ndarray:
    """``array[a:b]`` (as ``dtype``) in memory: from a memory map (or a ``.npy`` file,
    mapped) a copy, its pages released; from anything else ``np.asarray`` of the rows (a
    view where no conversion is needed) unless ``copy``.

    Parameters
    ----------
    array : array_like, str or Path
        Possibly an ``np.memmap``, or the path of a ``.npy`` file.
    a, b : int
        The rows.
    dtype : dtype, optional
        Of the result (default the array's).
    copy : bool
        Always a new array (one the caller may write to).

    Returns
    -------
    np.ndarray
        Never a view of a memory map.
    """
    if isinstance(array, (str, Path)):
        array = np.load(array, mmap_mode="r")
    view = array[a:b]
    if not copy and not (isinstance(view, np.ndarray) and _mapping_of(view)[0] is not None):
        return np.asarray(view, dtype=dtype)
    out = np.array(view, dtype=dtype, copy=True)
    release(view)
    return out
