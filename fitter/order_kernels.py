"""Compiled order statistics of the partial fit's diffuse estimate (:mod:`fitter.diffuse`):
a per-column quantile over a mask (numba, compiled once and cached on disk).

numpy's form sorts the whole (Q, N) array along its strided sample axis; a quantile needs
only two order statistics of each column's masked values, which a selection finds in
O(Q) per column. The interpolation is numpy's form's, so the values are the same.
"""
from __future__ import annotations

import numba
import numpy as np


@numba.njit(cache=True, nogil=True)
def _select(v, n, k):
    """Reorders ``v[:n]`` in place so that ``v[k]`` is its k-th smallest, the values
    before it not larger and those after not smaller (Hoare's quickselect, median of
    three; NaN compares false, so values are expected finite or ±inf)."""
    lo, hi = 0, n - 1
    while hi > lo:
        mid = (lo + hi) // 2
        if v[mid] < v[lo]:
            v[mid], v[lo] = v[lo], v[mid]
        if v[hi] < v[lo]:
            v[hi], v[lo] = v[lo], v[hi]
        if v[hi] < v[mid]:
            v[hi], v[mid] = v[mid], v[hi]
        pivot = v[mid]
        i, j = lo, hi
        while i <= j:
            while v[i] < pivot:
                i += 1
            while pivot < v[j]:
                j -= 1
            if i <= j:
                v[i], v[j] = v[j], v[i]
                i += 1
                j -= 1
        if k <= j:
            hi = j
        elif k >= i:
            lo = i
        else:
            return


@numba.njit(cache=True, nogil=True)
def masked_quantile(a, mask, q):
    """Per-column quantile ``q`` of ``a`` (Q, N) over the rows where ``mask`` (linear
    interpolation between order statistics, as ``numpy.quantile``); NaN for a column with
    none. NaN values rank last among a column's masked values."""
    rows, n = a.shape
    out = np.empty(n)
    cnt = np.zeros(n, np.int64)
    buf = np.empty((n, rows))            # each column's masked values, contiguous
    for j in range(rows):                # row by row: the (Q, N) arrays' own order
        for t in range(n):
            if mask[j, t]:
                buf[t, cnt[t]] = a[j, t]
                cnt[t] += 1
    for t in range(n):
        c = cnt[t]
        if c == 0:
            out[t] = np.nan
            continue
        pos = q * (c - 1)
        lo = int(np.floor(pos))
        part = buf[t]
        _select(part, c, lo)
        v_lo = part[lo]
        v_hi = v_lo
        if lo + 1 < c:                   # the next order statistic: the least above lo
            v_hi = part[lo + 1]
            for j in range(lo + 2, c):
                if part[j] < v_hi:
                    v_hi = part[j]
        out[t] = v_lo + (pos - lo) * (v_hi - v_lo) if np.isfinite(v_hi) else v_lo
    return out
