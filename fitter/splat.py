"""Splatting per-sample values into the NDF grid, push-pull on the projected disk and
the observed region (docs/method.md §5.4).

The partial fit splats the *ratio* of E_q to a smooth base lobe (:mod:`fitter.prior`)
bilinearly into the grid; the table is base × ratio. A ratio varies far less across a
bin than a peaked D, so the bin-centre values are not smeared by the offsets of the
samples from the centres. Bins that hold little sample weight (the rig's half vectors
leave gaps between LED tracks, widest near the pole where bins are tiny) take the ratio
splatted on a raster over the projected disk (h_x, h_y) and filled there by push-pull
(Gortler et al. 1996), where neighbouring cells are close in angle everywhere
(:func:`splat_and_fill`).

The observed region is the set of bins whose half vector lies in the closure (one cell)
of the cells of a 2D raster over the projected hemisphere (h_x, h_y) that hold samples;
filled values are used inside it only. A raster in (h_x, h_y) rather than in (ring,
azimuth) indices keeps the near-pole bins, which are tiny, together
(:func:`observed_region`).
"""
from __future__ import annotations

from functools import lru_cache

import numpy as np
import scipy.sparse as sp

from microfacet.grid import NDFGrid

from . import splat_kernels as kernels

#: Cells per side of the raster over the projected disk on which holes in the observed
#: region are filled (:func:`splat_and_fill`); a cell is 1/32 of the disk's radius
#: (≈ 1.8° near the pole), about the spacing of the rig's half vectors.
FILL_RASTER = 64
#: Summed splat weight at which a bin (or raster cell) counts as sampled; below it, its
#: value blends towards the filled one.
FULL_WEIGHT = 0.25


class Splat:
    """Weighted bilinear splatting of per-sample values (Q, N) of N texels into N grids of
    ``size`` cells, for a fixed stencil (4 × (Q, N) cell indices and weights), held per
    texel (N, Q, 4) for the compiled kernels of :mod:`fitter.splat_kernels`."""

    def __init__(self, stencil, size: int):
        idx, w = stencil
        q, n = idx[0].shape
        self.n, self.size = n, size
        self.idx = np.ascontiguousarray(np.stack(idx, -1).transpose(1, 0, 2), dtype=np.int32)
        self.w = np.ascontiguousarray(np.stack([np.broadcast_to(wk, (q, n)) for wk in w], -1)
                                      .transpose(1, 0, 2), dtype=np.float32)

    def __call__(self, values, weights):
        """Weighted means (0 where no weight) and summed weights, both (N, size)."""
        return kernels.splat_sums(self.idx, self.w, kernels.texel_major(values), kernels.texel_major(weights),
                                  self.size)

    def weights(self, weights):
        """The summed weights alone (N, size), as :meth:`__call__` returns them."""
        return kernels.splat_weights(self.idx, self.w, kernels.texel_major(weights), self.size)

    def gather(self, tables):
        """The adjoint of splatting: flat tables (N, size) interpolated bilinearly at the
        samples, (Q, N) (the lookup ``eval`` makes, on the stencil's own cells)."""
        return kernels.transposed(kernels.gather(self.idx, self.w, np.ascontiguousarray(tables, np.float64)))


# -- push-pull (Gortler et al. 1996) -------------------------------------------------------
def push_pull(values, weights):
    """Fill (N, a, b) ``values`` where ``weights`` (in [0, 1]) are low, from a pyramid of
    weighted averages (Gortler et al. 1996: 2 × 2 blocks down, bilinear up, edges
    clamped); bins with weight 1 keep their values. Computed in float32
    (:func:`fitter.splat_kernels.push_pull`)."""
    w = np.clip(weights, 0.0, 1.0).astype(np.float32)
    v = np.where(w > 0, values, 0.0).astype(np.float32)
    return kernels.push_pull(np.ascontiguousarray(v * w), np.ascontiguousarray(w))


# -- filling on the projected disk ---------------------------------------------------------
def disk_stencil(h, raster: int):
    """Bilinear stencil of unit vectors (..., 3) on a raster × raster grid of cell centres
    over the projected disk (h_x, h_y) ∈ [−1, 1]²: 4 flat cell indices, 4 weights."""
    x = np.clip((h[..., :2] + 1.0) * (0.5 * raster) - 0.5, 0.0, raster - 1.0)
    i0 = np.minimum(np.floor(x).astype(np.int64), raster - 2)
    f = x - i0
    (cx, cy), (fx, fy) = np.moveaxis(i0, -1, 0), np.moveaxis(f, -1, 0)
    idx = (cy * raster + cx, cy * raster + cx + 1, (cy + 1) * raster + cx, (cy + 1) * raster + cx + 1)
    w = ((1 - fy) * (1 - fx), (1 - fy) * fx, fy * (1 - fx), fy * fx)
    return idx, w


@lru_cache(maxsize=4)
def _bin_disk_stencil(grid: NDFGrid, raster: int):
    """Bilinear stencil of the grid's bin centres on the disk raster: (bins, 4) cell
    indices and weights."""
    idx, w = disk_stencil(grid.centre_directions.reshape(-1, 3), raster)
    return np.stack(idx, -1).astype(np.int64), np.stack(w, -1).astype(np.float64)


@lru_cache(maxsize=4)
def _bin_disk_lookup(grid: NDFGrid, raster: int) -> sp.csr_matrix:
    """The same as a sparse (raster², bins) matrix: ``cells @ M`` interpolates every
    texel's raster at once."""
    idx, w = _bin_disk_stencil(grid, raster)
    bins = np.repeat(np.arange(grid.size), 4)
    return sp.csr_matrix((w.ravel(), (idx.ravel(), bins)), shape=(raster * raster, grid.size))


def fill_on_disk(grid: NDFGrid, splat: Splat, values, weights, raster: int = FILL_RASTER):
    """Per-sample ``values`` (Q, N) splatted (``splat``, made with :func:`disk_stencil` at
    ``raster``) on a raster over the projected disk (h_x, h_y), filled by push-pull and
    looked up bilinearly at the centres of the grid's bins: (N, grid.size). There,
    neighbouring cells are close in angle everywhere; in (ring, φ) index space the
    pyramid's blocks near the pole span tens of degrees of θ and would leak the values
    of one lobe into the gaps of another."""
    cells, cw = splat(values, weights)
    n = cells.shape[0]
    filled = push_pull(cells.reshape(n, raster, raster),
                       np.minimum(cw / FULL_WEIGHT, 1.0).reshape(n, raster, raster)).reshape(n, -1)
    return np.asarray(filled @ _bin_disk_lookup(grid, raster))


def splat_and_fill(grid: NDFGrid, splat: Splat, splat_disk: Splat, values, weights, region):
    """Per-sample ``values`` (Q, N) splatted into the grid's bins (``splat``): (N, grid.size),
    in the bins of ``region`` (N, grid.size) bool, the observed region (0 elsewhere).
    Bins of little sample weight (summed < FULL_WEIGHT) blend towards the values filled
    over the projected disk (:func:`fill_on_disk`, ``splat_disk`` at FILL_RASTER); one
    compiled pass per texel (:func:`fitter.splat_kernels.splat_and_fill`)."""
    raster = int(round(np.sqrt(splat_disk.size)))
    lut_idx, lut_w = _bin_disk_stencil(grid, raster)
    return kernels.splat_and_fill(splat.idx, splat.w, splat_disk.idx, splat_disk.w, kernels.texel_major(values),
                                  kernels.texel_major(weights), lut_idx, lut_w, np.ascontiguousarray(region, bool),
                                  raster, FULL_WEIGHT)


# -- the observed region -------------------------------------------------------------------
def _disk_cells(h, raster: int):
    """Cell index of unit vectors (..., 3) in a raster × raster grid over (h_x, h_y)."""
    ij = np.clip(np.floor((h[..., :2] + 1.0) * (0.5 * raster)).astype(np.int64), 0, raster - 1)
    return ij[..., 1] * raster + ij[..., 0]


def _dilate(mask, r):
    out = mask.copy()
    for di in range(-r, r + 1):
        for dj in range(-r, r + 1):
            if di or dj:
                out |= _shift(mask, di, dj)
    return out


def _shift(mask, di, dj):
    """Shift (N, G, G) booleans by (di, dj) cells, filling with False."""
    out = np.zeros_like(mask)
    g = mask.shape[1]
    si, di_ = slice(max(di, 0), g + min(di, 0)), slice(max(-di, 0), g + min(-di, 0))
    sj, dj_ = slice(max(dj, 0), g + min(dj, 0)), slice(max(-dj, 0), g + min(-dj, 0))
    out[:, si, sj] = mask[:, di_, dj_]
    return out


def observed_region(grid: NDFGrid, h, use, raster: int = 32, close: int = 1):
    """(N, grid.size) bool: bins inside the region covered by the samples ``use`` (Q, N)
    at half vectors ``h`` (Q, N, 3): the morphological closing (radius ``close`` cells)
    of the occupied cells of a raster over (h_x, h_y)."""
    n = use.shape[1]
    cells = _disk_cells(h, raster)
    flat = (np.arange(n)[None, :] * raster * raster + cells)[use]
    occ = np.bincount(flat, minlength=n * raster * raster).reshape(n, raster, raster) > 0
    closed = ~_dilate(~_dilate(occ, close), close) if close else occ
    bin_cells = _disk_cells(grid.centre_directions.reshape(-1, 3), raster)
    return np.ascontiguousarray(closed.reshape(n, -1)[:, bin_cells])   # as the kernels take it
