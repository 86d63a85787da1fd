"""Compiled order statistics of the partial fit's diffuse estimate (:mod:`fitter.diffuse`):
a per-column quantile over a mask (numba, compiled once and cached on disk).

numpy's form sorts the whole (Q, N) array along its strided sample axis; a quantile needs
only two order statistics of each column's masked values, which a selection finds in
O(Q) per column. The interpolation is numpy's form's, so the values are the same.
"""
from __future__ import annotations

import numpy as np

from .jit import kernel


@kernel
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


@kernel
def _quantile(part, c, q):
    """The quantile ``q`` of the ``c`` values ``part[:c]`` (reordered), interpolated
    linearly between order statistics as ``numpy.quantile`` does; NaN for none."""
    if c == 0:
        return np.nan
    pos = q * (c - 1)
    lo = int(np.floor(pos))
    _select(part, c, lo)
    v_lo = part[lo]
    v_hi = v_lo
    if lo + 1 < c:                   # the next order statistic: the least above lo
        v_hi = part[lo + 1]
        for j in range(lo + 2, c):
            if part[j] < v_hi:
                v_hi = part[j]
    return v_lo + (pos - lo) * (v_hi - v_lo) if np.isfinite(v_hi) else v_lo


#: Columns gathered at a time: their buffers' rows stay in the L1 cache while the
#: (Q, N) arrays are read row by row (one buffer per column of all N thrashed it).
_BLOCK = 64


@kernel
def masked_quantile(a, mask, q):
    """Per-column quantile ``q`` of ``a`` (Q, N) over the rows where ``mask`` (linear
    interpolation between order statistics, as ``numpy.quantile``); NaN for a column with
    none. NaN values rank last among a column's masked values."""
    rows, n = a.shape
    out = np.empty(n)
    cnt = np.zeros(_BLOCK, np.int64)
    buf = np.empty((_BLOCK, rows))       # the block's columns' masked values, contiguous
    for t0 in range(0, n, _BLOCK):
        t1 = min(t0 + _BLOCK, n)
        cnt[:] = 0
        for j in range(rows):            # row by row: the (Q, N) arrays' own order
            for t in range(t0, t1):
                if mask[j, t]:
                    buf[t - t0, cnt[t - t0]] = a[j, t]
                    cnt[t - t0] += 1
        for t in range(t0, t1):
            out[t] = _quantile(buf[t - t0], cnt[t - t0], q)
    return out


@kernel
def dim_median(rho, valid, spec_y, chroma, dim_fraction):
    """:func:`fitter.diffuse.prior_diffuse`'s medians (N, 3), NaN where none: per texel,
    the samples ``valid`` (Q, N) whose specular ``spec_y`` (Q, N) is at most its
    ``dim_fraction`` quantile over them, and the median over those of ρ (Q, N, 3) −
    spec_y × ``chroma`` (N, 3) per channel (an infinite spec_y counts as the largest
    float, as ``numpy.nan_to_num`` makes it)."""
    rows, n = valid.shape
    threshold = masked_quantile(spec_y, valid, dim_fraction)
    out = np.empty((n, 3))
    cnt = np.zeros(_BLOCK, np.int64)
    buf = np.empty((3, _BLOCK, rows))
    big = np.finfo(np.float64).max
    for t0 in range(0, n, _BLOCK):
        t1 = min(t0 + _BLOCK, n)
        cnt[:] = 0
        for j in range(rows):
            for t in range(t0, t1):
                s = spec_y[j, t]
                if valid[j, t] and s <= threshold[t]:
                    s = min(max(s, -big), big)
                    c = cnt[t - t0]
                    for ch in range(3):
                        buf[ch, t - t0, c] = rho[j, t, ch] - s * chroma[t, ch]
                    cnt[t - t0] = c + 1
        for t in range(t0, t1):
            for ch in range(3):
                out[t, ch] = _quantile(buf[ch, t - t0], cnt[t - t0], 0.5)
    return out
