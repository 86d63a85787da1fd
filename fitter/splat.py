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
from . import stencil_kernels as stencils

#: Cells per side of the raster over the projected disk on which holes in the observed
#: region are filled (:func:`splat_and_fill`); a cell is 1/32 of the disk's radius
#: (≈ 1.8° near the pole), about the spacing of the rig's half vectors.
FILL_RASTER = 64
#: Summed splat weight at which a bin (or raster cell) counts as sampled; below it, its
#: value blends towards the filled one.
FULL_WEIGHT = 0.25


class Splat:
    """Weighted bilinear splatting of per-sample values (Q, N) of N texels into N grids of
    ``size`` cells, for a fixed stencil held per texel, ``idx`` (N, Q, 4) int32 cell
    indices and ``w`` (N, Q, 4) float32 weights, as the compiled kernels of
    :mod:`fitter.splat_kernels` take it (:meth:`on_grid`, :meth:`on_disk`)."""

    def __init__(self, idx, w, size: int):
        self.n, self.size = idx.shape[0], size
        self.idx = np.ascontiguousarray(idx, np.int32)
        self.w = np.ascontiguousarray(w, np.float32)

    @classmethod
    def on_grid(cls, grid: NDFGrid, h_t) -> Splat:
        """Into the bins of ``grid``, for half vectors ``h_t`` (N, Q, 3), texel-major: the
        bilinear stencil of the renderer's lookup (:func:`microfacet.ops.bilinear_stencil`)."""
        idx, w = _texel_major_stencil(h_t.shape[:2], np.float32)
        stencils.grid_stencil(*grid.continuous_coords(h_t), grid.n_theta, grid.n_phi, idx, w)
        return cls(idx, w, grid.size)

    @classmethod
    def on_disk(cls, h_t, raster: int) -> Splat:
        """Onto the raster × raster cells over the projected disk, for ``h_t`` (N, Q, 3)
        (:func:`fitter.stencil_kernels.disk_stencil`)."""
        idx, w = _texel_major_stencil(h_t.shape[:2], np.float32)
        stencils.disk_stencil(np.ascontiguousarray(h_t, np.float64), raster, idx, w)
        return cls(idx, w, raster * raster)

    def touched(self, use):
        """(N, size) bool: the cells where a splat of the samples ``use`` (Q, N) bool
        holds weight (where the summed weights of :meth:`__call__` are > 0)."""
        return stencils.touched(self.idx, self.w, np.ascontiguousarray(use.T), self.size)

    def __call__(self, values, weights):
        """Weighted means (0 where no weight) and summed weights, both (N, size)."""
        return kernels.splat_sums(self.idx, self.w, kernels.texel_major(values), kernels.texel_major(weights),
                                  self.size)

    def gather(self, tables):
        """The adjoint of splatting: flat tables (N, size) interpolated bilinearly at the
        samples, (Q, N) (the lookup ``eval`` makes, on the stencil's own cells)."""
        return kernels.transposed(kernels.gather(self.idx, self.w, np.ascontiguousarray(tables, np.float64)))


def _texel_major_stencil(shape, dtype):
    """Empty (N, M, 4) cell indices (int32) and weights (``dtype``) of a stencil."""
    return np.empty((*shape, 4), np.int32), np.empty((*shape, 4), dtype)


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
@lru_cache(maxsize=4)
def _bin_disk_stencil(grid: NDFGrid, raster: int):
    """Bilinear stencil of the grid's bin centres on the disk raster
    (:func:`fitter.stencil_kernels.disk_stencil`): (bins, 4) cell indices and weights."""
    idx, w = _texel_major_stencil((1, grid.size), np.float64)
    stencils.disk_stencil(grid.centre_directions.reshape(1, -1, 3), raster, idx, w)
    return idx[0].astype(np.int64), w[0]


@lru_cache(maxsize=4)
def _bin_disk_lookup(grid: NDFGrid, raster: int) -> sp.csr_matrix:
    """The same as a sparse (raster², bins) matrix: ``cells @ M`` interpolates every
    texel's raster at once."""
    idx, w = _bin_disk_stencil(grid, raster)
    bins = np.repeat(np.arange(grid.size), 4)
    return sp.csr_matrix((w.ravel(), (idx.ravel(), bins)), shape=(raster * raster, grid.size))


def fill_on_disk(grid: NDFGrid, splat: Splat, values, weights, raster: int = FILL_RASTER):
    """Per-sample ``values`` (Q, N) splatted (``splat``, made by :meth:`Splat.on_disk` at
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


def held_out_table_errors(grid: NDFGrid, splat: Splat, splat_disk: Splat, values, weights, folds, region, prior,
                          e, scale):
    """Per fold f of ``folds`` (Q,) (in the order of ``np.unique``) and texel: Σ over the
    samples of fold f of (scale (prior × r − e))², r the table of :func:`splat_and_fill`
    made without fold f (1 outside ``region`` and where not positive), interpolated at
    the sample: (F, N); per-sample arrays (Q, N). The cross-validation of
    :func:`fitter.validation.held_out_errors`, in one compiled pass per texel and fold
    (:func:`fitter.splat_kernels.held_out_table_errors`) that evaluates the table only
    where the held-out samples read it."""
    raster = int(round(np.sqrt(splat_disk.size)))
    lut_idx, lut_w = _bin_disk_stencil(grid, raster)
    folds = np.asarray(folds)
    return kernels.held_out_table_errors(
        splat.idx, splat.w, splat_disk.idx, splat_disk.w, *(kernels.texel_major(a) for a in (values, weights)),
        folds, np.unique(folds), lut_idx, lut_w, np.ascontiguousarray(region, bool), raster, FULL_WEIGHT,
        *(kernels.texel_major(a) for a in (prior, e, scale)))


# -- the observed region -------------------------------------------------------------------
def observed_region(grid: NDFGrid, h_t, use, raster: int = 32, close: int = 1):
    """(N, grid.size) bool: bins inside the region covered by the samples ``use`` (Q, N)
    at half vectors ``h_t`` (N, Q, 3, texel-major): the morphological closing (radius
    ``close`` cells) of the occupied cells of a raster over (h_x, h_y)
    (:func:`fitter.stencil_kernels.occupied_raster`)."""
    closed = stencils.occupied_raster(np.ascontiguousarray(h_t, np.float64), np.ascontiguousarray(use.T),
                                      raster, close)
    bin_cells = stencils.disk_cells(grid.centre_directions.reshape(-1, 3), raster)
    return np.ascontiguousarray(closed[:, bin_cells])   # as the kernels take it
