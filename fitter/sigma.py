"""σ(k) of NDF tables at the sample directions, as the renderer computes it
(docs/method.md §2; the iteration of §5.5).

σ(k) = ∫ D(h) max(0, k·h) dω is linear in the table D, so for one grid it is a matrix:
the projected-area rows of the coarse σ table of :mod:`microfacet.tables`, looked up
bilinearly exactly as :class:`microfacet.brdf.BRDF` renders. :class:`SigmaLookup` applies
it to a chunk of texels at once.
"""
from __future__ import annotations

from functools import lru_cache

import numpy as np

from microfacet.grid import NDFGrid
from microfacet.tables import SIGMA_GRID

from . import stencil_kernels
from .splat_kernels import gather, transposed


@lru_cache(maxsize=4)
def _sigma_matrix(grid: NDFGrid, sigma_grid: NDFGrid) -> np.ndarray:
    """(sigma_grid.size, grid.size) float32 S with S @ D = σ at the σ-table directions."""
    dirs = sigma_grid.centre_directions.reshape(-1, 3)
    return np.concatenate([grid.projected_area_matrix(dirs[a:a + 256])
                           for a in range(0, len(dirs), 256)]).astype(np.float32)


class SigmaLookup:
    """σ(i_q) and σ(o) of a chunk of texels for any tables D, by matrix products.

    Only the σ-table cells that the chunk's directions touch are computed: σ_cells =
    D @ S_usedᵀ (one GEMM), then the bilinear stencil of :func:`microfacet.brdf.lookup`.
    """

    def __init__(self, grid: NDFGrid, wi, wo, sigma_grid: NDFGrid = SIGMA_GRID):
        # one view: σ(o) once per texel, (1, N, 3); several cameras: one per sample
        wo = wo[None] if wo.ndim == 2 else wo
        self.q = len(wi)
        k = np.ascontiguousarray(np.concatenate([wi, wo], axis=0).transpose(1, 0, 2))   # (N, Q + 1 or 2Q, 3)
        # per texel (N, Q+1, 4), as fitter.splat_kernels.gather takes a stencil
        self.idx = np.empty((*k.shape[:2], 4), np.int32)
        self.w = np.empty((*k.shape[:2], 4))
        stencil_kernels.grid_stencil(*sigma_grid.continuous_coords(k), sigma_grid.n_theta, sigma_grid.n_phi,
                                     self.idx, self.w)
        used = stencil_kernels.used_cells(self.idx, sigma_grid.size)   # idx now names places in `used`
        self.S = _sigma_matrix(grid, sigma_grid)[used]                # (U, size)

    def __call__(self, tables, rows=None):
        """σ(i) (Q, N) and σ(o) ((1, N) for one view, (Q, N) per sample) for flat
        tables (N, size); or, with ``rows`` (N,), for texel t the table ``tables[rows[t]]``
        (M, size): the GEMM then runs over the M distinct tables only (a row of the
        product does not depend on the other rows, up to the float32 rounding of the
        BLAS kernel it picks for M rows, which tests/fitter/test_compiled_kernels.py
        bounds)."""
        cells = tables.astype(np.float32) @ self.S.T                  # (N or M, U)
        cells = cells if rows is None else cells[rows]
        s = transposed(gather(self.idx, self.w, cells))               # the bilinear lookup
        return s[:self.q], s[self.q:]
