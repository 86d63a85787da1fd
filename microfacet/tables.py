"""What rendering needs beside the NDF itself (method.md §3): σ(k) tables and the
sampling distribution over bins. Derived from the NDF tables, never stored."""
from __future__ import annotations

import numpy as np

from .grid import NDFGrid

#: Directions k at which σ(k) is tabulated: cell centres, uniform in θ_k and φ_k.
SIGMA_GRID = NDFGrid(n_theta=32, n_phi=48, warp_exponent=1.0)


def sigma_tables(grid: NDFGrid, tables, sigma_grid: NDFGrid = SIGMA_GRID, chunk: int = 4096):
    """σ(k) = ∫ max(0, k·h) D(h) dω at the centres of ``sigma_grid`` for each table.

    ``tables`` (K, n_theta, n_phi) → (K, sigma_grid.n_theta, sigma_grid.n_phi).
    """
    tables = np.asarray(tables, dtype=np.float64).reshape(-1, grid.size)
    S = grid.projected_area_matrix(sigma_grid.centre_directions.reshape(-1, 3))
    out = np.empty((len(tables), sigma_grid.size))
    for a in range(0, len(tables), chunk):
        out[a:a + chunk] = tables[a:a + chunk] @ S.T
    return out.reshape(-1, *sigma_grid.shape)


def bin_masses(grid: NDFGrid, tables) -> np.ndarray:
    """Per-bin probabilities ∝ D(h_b) cos θ_b dω_b, each table summing to 1, shape (K, size).

    Sampling picks a bin by these and a direction uniformly in solid angle inside it,
    so the sampling density is piecewise constant: mass_b / dω_b.
    """
    tables = np.asarray(tables, dtype=np.float64).reshape(-1, grid.size)
    w = (np.cos(grid.theta_centres)[:, None] * grid.solid_angles).ravel()
    m = np.maximum(tables, 0.0) * w
    total = m.sum(axis=1, keepdims=True)
    if np.any(total <= 0):
        raise ValueError("an NDF table is zero everywhere")
    return m / total
