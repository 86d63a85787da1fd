"""The full BRDF of docs/method.md §2 for a material, evaluated with numpy.

This is the reference evaluation: the rig's closed-form check, the fitter's forward
model and the tests use it; the Mitsuba plugin evaluates the same formulas from
:mod:`microfacet.ops` in Dr.Jit.
"""
from __future__ import annotations

import numpy as np

from . import ops
from .grid import NDFGrid, rotate_z
from .material import Material
from .tables import SIGMA_GRID, sigma_tables


def lookup(grid: NDFGrid, flat_tables: np.ndarray, table_index, v) -> np.ndarray:
    """Bilinear lookup of table ``table_index`` (...,) at unit directions ``v`` (..., 3);
    ``flat_tables`` has shape (K, grid.size)."""
    idx, w = ops.bilinear_stencil(ops.NP, *grid.continuous_coords(v), grid.n_theta, grid.n_phi)
    t = np.asarray(table_index)
    return sum(wk * flat_tables[t, ik] for ik, wk in zip(idx, w))


class BRDF:
    """f(x, i, o) of a :class:`Material`, texel by texel (nearest texel, no filtering)."""

    def __init__(self, material: Material, sigma_grid: NDFGrid = SIGMA_GRID):
        self.material = material
        self.sigma_grid = sigma_grid
        self._ndf = material.ndf.reshape(material.n_ndfs, -1).astype(np.float64)
        self._sigma = sigma_tables(material.grid, material.ndf, sigma_grid).reshape(
            material.n_ndfs, -1)

    def _canonical(self, rows, cols, v):
        """Table index of each texel, and ``v`` turned into the table's frame."""
        m = self.material
        return m.ndf_index[rows, cols], rotate_z(v, -m.rotation[rows, cols])

    def ndf(self, rows, cols, h):
        t, hc = self._canonical(rows, cols, h)
        return lookup(self.material.grid, self._ndf, t, hc)

    def sigma(self, rows, cols, k):
        """Projected area σ(k) of each texel's microsurface seen from k (docs/method.md §2)."""
        t, kc = self._canonical(rows, cols, k)
        return lookup(self.sigma_grid, self._sigma, t, kc)

    def masking(self, rows, cols, k):
        """G1(k) = (k·n) / σ(k) (Ashikhmin, Premože and Shirley 2000; docs/method.md §2)."""
        return np.maximum(k[..., 2], 0.0) / self.sigma(rows, cols, k)

    def specular(self, rows, cols, wi, wo):
        """The microfacet term without k_s: F̂(i·h; η) D(h) / (4 σ(i) σ(o)), shape (...,)."""
        h = wi + wo
        h = h / np.linalg.norm(h, axis=-1, keepdims=True)
        fr = ops.fresnel_normalised(ops.NP, np.sum(wi * h, -1), self.material.eta[rows, cols])
        d = self.ndf(rows, cols, h)
        return ops.specular_brdf(1.0, fr, d, self.sigma(rows, cols, wi), self.sigma(rows, cols, wo))

    def __call__(self, rows, cols, wi, wo) -> np.ndarray:
        """f (..., 3) for unit directions wi, wo (..., 3) in the texel frame; 0 below the
        horizon."""
        m = self.material
        up = (wi[..., 2] > 0) & (wo[..., 2] > 0)
        spec = np.where(up, self.specular(rows, cols, wi, wo), 0.0)
        f = ops.diffuse_brdf(m.albedo[rows, cols]) + m.ks[rows, cols] * spec[..., None]
        return np.where(up[..., None], f, 0.0)
