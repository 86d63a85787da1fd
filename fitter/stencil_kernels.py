"""Compiled stencils of a chunk's inputs (:meth:`fitter.partial.PartialNDFFit._prepare`):
the bilinear stencils of the samples in the NDF grid, in the σ table and on the disk
raster of push-pull, the bins the samples touch and the observed region's raster
(numba, compiled once and cached on disk).

Each is written texel-major, (N, M, 4), as the kernels of :mod:`fitter.splat_kernels`
take it, in one pass from texel-major inputs. Built with numpy, each stencil was four
(M, N) arrays, stacked and transposed to that layout: those copies, at 2048 texels ×
400 samples, cost more than the arithmetic (docs/benchmarks.md, "Compiled kernels, bit
for bit"). The grid stencil is :func:`microfacet.ops.bilinear_stencil` (the renderer's
lookup) to the bit; tests/fitter/test_compiled_kernels.py checks each against a numpy
form.
"""
from __future__ import annotations

import math

import numpy as np

from .jit import kernel


@kernel(inline="always")
def _corners(idx, w, a, b, r0, r1, j0, j1, t, s):
    """Sample (a, b)'s four cells (rows r0, r1 × columns j0, j1, flat) and their bilinear
    weights at the fractions t (between the rows) and s (between the columns)."""
    idx[a, b, 0], idx[a, b, 1], idx[a, b, 2], idx[a, b, 3] = r0 + j0, r0 + j1, r1 + j0, r1 + j1
    w[a, b, 0] = (1.0 - t) * (1.0 - s)
    w[a, b, 1] = (1.0 - t) * s
    w[a, b, 2] = t * (1.0 - s)
    w[a, b, 3] = t * s


@kernel
def grid_stencil(fu, fv, n_theta, n_phi, idx, w):
    """:func:`microfacet.ops.bilinear_stencil` of continuous grid coordinates ``fu``,
    ``fv`` (N, M) into ``idx`` (N, M, 4) flat cell indices and ``w`` (N, M, 4) weights:
    clamped in the ring direction, periodic in azimuth."""
    n, m = fu.shape
    for a in range(n):
        for b in range(m):
            u = min(max(fu[a, b], 0.0), n_theta - 1.0)
            i0 = min(int(math.floor(u)), n_theta - 2)
            t = u - i0
            j0f = math.floor(fv[a, b])
            s = fv[a, b] - j0f
            j0 = int(j0f)
            if j0 < 0:
                j0 += n_phi
            j1 = j0 + 1 - n_phi if j0 + 1 >= n_phi else j0 + 1
            _corners(idx, w, a, b, i0 * n_phi, i0 * n_phi + n_phi, j0, j1, t, s)


@kernel
def disk_stencil(h_t, raster, idx, w):
    """The bilinear stencil of unit vectors ``h_t`` (N, M, 3) on the raster × raster cell
    centres over the projected disk (h_x, h_y) ∈ [−1, 1]², clamped at its edges, into
    ``idx``, ``w`` (N, M, 4) (:meth:`fitter.splat.Splat.on_disk`)."""
    n, m = h_t.shape[0], h_t.shape[1]
    half = 0.5 * raster
    for a in range(n):
        for b in range(m):
            x = min(max((h_t[a, b, 0] + 1.0) * half - 0.5, 0.0), raster - 1.0)
            y = min(max((h_t[a, b, 1] + 1.0) * half - 0.5, 0.0), raster - 1.0)
            cx, cy = min(int(math.floor(x)), raster - 2), min(int(math.floor(y)), raster - 2)
            _corners(idx, w, a, b, cy * raster, cy * raster + raster, cx, cx + 1, y - cy, x - cx)


@kernel
def touched(idx, w, use_t, size):
    """(N, size) bool: the cells that some sample ``use_t`` (N, M) spreads weight to
    through the stencil ``idx``, ``w`` (N, M, 4) (where a splat of ``use_t`` is > 0)."""
    n, m = use_t.shape
    out = np.zeros((n, size), np.bool_)
    for a in range(n):
        for b in range(m):
            if use_t[a, b]:
                for k in range(4):
                    if w[a, b, k] > 0:
                        out[a, idx[a, b, k]] = True
    return out


@kernel
def used_cells(idx, size):
    """The cells (ascending) that ``idx`` (N, M, 4) names, and ``idx`` renumbered in place
    to their places among them."""
    seen = np.zeros(size, np.bool_)
    flat = idx.reshape(idx.size)
    for k in range(flat.size):
        seen[flat[k]] = True
    used = np.flatnonzero(seen)
    place = np.zeros(size, idx.dtype)
    for k in range(used.size):
        place[used[k]] = k
    for k in range(flat.size):
        flat[k] = place[flat[k]]
    return used


@kernel(inline="always")
def _disk_cell(hx, hy, raster):
    """The flat cell (row h_y, column h_x) of a unit vector in the raster × raster grid
    over the projected disk (h_x, h_y) ∈ [−1, 1]², edges clamped."""
    i = min(max(int(math.floor((hx + 1.0) * (0.5 * raster))), 0), raster - 1)
    j = min(max(int(math.floor((hy + 1.0) * (0.5 * raster))), 0), raster - 1)
    return j * raster + i


@kernel
def disk_cells(h, raster):
    """:func:`_disk_cell` of unit vectors ``h`` (M, 3): (M,) flat cells."""
    out = np.empty(h.shape[0], np.int64)
    for k in range(h.shape[0]):
        out[k] = _disk_cell(h[k, 0], h[k, 1], raster)
    return out


@kernel
def occupied_raster(h_t, use_t, raster, close):
    """:func:`fitter.splat.observed_region`'s raster: (N, raster²) bool, the morphological
    closing (radius ``close`` cells, square) of the raster × raster cells over (h_x, h_y)
    that hold a sample ``use_t`` (N, M) at half vectors ``h_t`` (N, M, 3)."""
    n, m = use_t.shape
    out = np.zeros((n, raster * raster), np.bool_)
    occ = np.zeros((raster, raster), np.bool_)
    grown = np.zeros((raster, raster), np.bool_)
    flat = occ.reshape(raster * raster)
    for a in range(n):
        occ[:] = False
        for b in range(m):
            if use_t[a, b]:
                flat[_disk_cell(h_t[a, b, 0], h_t[a, b, 1], raster)] = True
        if close:
            _dilate(occ, grown, close, True)            # dilation of the cells
            _dilate(grown, occ, close, False)           # erosion: dilation of the empty ones
        out[a] = occ.ravel()
    return out


@kernel
def _dilate(src, dst, r, value):
    """``dst`` = the cells within ``r`` (square) of a cell of ``src`` equal to ``value``,
    cells beyond the edge counting as not ``value``; as ``value`` (dilation) or its
    negation (erosion: ``dst`` holds the cells far from every cell not ``value``)."""
    g = src.shape[0]
    for i in range(g):
        for j in range(g):
            hit = False
            for di in range(max(i - r, 0), min(i + r, g - 1) + 1):
                for dj in range(max(j - r, 0), min(j + r, g - 1) + 1):
                    if src[di, dj] == value:
                        hit = True
            dst[i, j] = hit if value else not hit
