"""The GGX baseline (docs/method.md §7): our microfacet model (docs/method.md §2) with an
anisotropic GGX NDF turned by ψ and a Fresnel index η, fitted per texel as the Ward
baselines of :mod:`fitter.baselines` are (variable projection, a grid search, then
Levenberg–Marquardt), compiled per texel (:mod:`fitter.baseline_kernels`);

    g = F̂(i·h; η) D_GGX(h) / (4 σ(i) σ(o)),  σ(k) = (k·n)(1 + Λ(k))

(Smith = the projected area of docs/method.md §2). Its material folder renders with
``tabulated_microfacet``. It is also the partial fit's GGX start and joint fit
(:mod:`fitter.diffuse`, :mod:`fitter.joint_lobe`).
"""
from __future__ import annotations

import numpy as np

from microfacet import analytic, ops
from microfacet.grid import DEFAULT_GRID, NDFGrid
from microfacet.material import Material

from . import baseline_kernels as kernels
from .baselines import ALPHA_MAX, ALPHA_MIN, AnalyticBaseline, _anisotropic_grid, _per_sample, _texels, _wrap_angle

#: The GGX baseline's index of refraction during fitting: from the floor of
#: ops.ETA_FIT_RANGE (why it is not 1 is said there) to that of dense dielectrics.
GGX_ETA_RANGE = (ops.ETA_FIT_RANGE[0], 4.0)
#: The GGX baseline's θ = (log α_u, log α_v, ψ, log(η − 1)) stays within these (ψ is taken
#: mod π, not clipped), in the numpy and in the compiled fit.
_GGX_LO = np.array([np.log(ALPHA_MIN), np.log(ALPHA_MIN), -np.inf, np.log(GGX_ETA_RANGE[0] - 1.0)])
_GGX_HI = np.array([np.log(ALPHA_MAX), np.log(ALPHA_MAX), np.inf, np.log(GGX_ETA_RANGE[1] - 1.0)])
#: ... and a held η (``AnisotropicGGX(eta=...)``) anywhere in ops.ETA_FIT_RANGE.
_HELD_LO, _HELD_HI = (np.log(e - 1.0) for e in ops.ETA_FIT_RANGE)


def ggx_lobe(wi, wo, alpha_u, alpha_v, angle, eta):
    """F̂ D_GGX / (4 σ(i) σ(o)) of docs/method.md §2 with an anisotropic GGX NDF turned by
    ``angle`` about n, σ(k) = (k·n)(1 + Λ(k)) for Smith GGX (Heitz 2014); (Q, N). ``wo``
    (N, 3) or (Q, N, 3). One compiled pass over the samples
    (:func:`fitter.baseline_kernels.ggx_lobe`)."""
    wi = np.asarray(wi, np.float64)
    wo = np.broadcast_to(np.asarray(wo, np.float64), wi.shape)
    n = wi.shape[1]
    au, av, psi, e = (np.ascontiguousarray(np.broadcast_to(np.asarray(x, np.float64), (n,)))
                      for x in (alpha_u, alpha_v, angle, eta))
    return kernels.ggx_lobe(wi, wo, au, av, psi, e)


class AnisotropicGGX(AnalyticBaseline):
    """Our microfacet model (docs/method.md §2) with an anisotropic GGX NDF turned by ψ and a
    Fresnel index η: fitted in GGX_ETA_RANGE, or held at ``eta`` (a float or one per
    texel, in ops.ETA_FIT_RANGE) where the caller knows it. ``start`` (N, 4): θ =
    (log α_u, log α_v, ψ, log(η − 1)) to start Levenberg–Marquardt from, per texel,
    where a neighbour's fit of the same material gives one (:mod:`fitter.anchors`);
    rows of NaN (or None: every texel) start from the grid search."""

    name = "ggx_aniso"
    theta_names = ("log_alpha_u", "log_alpha_v", "angle", "log_eta_minus_1")

    def __init__(self, max_iter: int = 30, chunk: int = 1024, grid_samples: int = 64,
                 lm_samples: int = 256, tol: float = 1e-6, eta=None, start=None):
        super().__init__(max_iter, chunk, grid_samples, lm_samples, tol)
        self.eta = eta
        self.start = start

    def fit(self, samples) -> "AnisotropicGGX":
        n = np.asarray(samples.wi).shape[1]
        self._held = None if self.eta is None else np.clip(np.log(np.broadcast_to(
            np.asarray(self.eta, np.float64), (n,)) - 1.0), _HELD_LO, _HELD_HI)
        self._start = np.full((n, 4), np.nan) if self.start is None else np.array(self.start, np.float64)
        if self._start.shape != (n, 4):
            raise ValueError(f"start must be (N, 4) = ({n}, 4), not {self._start.shape}")
        return super().fit(samples)

    def _grid(self):
        g = _anisotropic_grid()
        return np.concatenate([g, np.full((len(g), 1), np.log(0.5))], axis=1)

    def _clip(self, theta):
        return np.clip(theta, _GGX_LO, _GGX_HI) if self.eta is None else np.clip(
            theta, np.r_[_GGX_LO[:3], _HELD_LO], np.r_[_GGX_HI[:3], _HELD_HI])

    def _bounds(self, texels, n):
        """θ's bounds (n, 4) for the ``texels`` (a slice) of a chunk, η held (lo = hi)
        where it is given."""
        lo, hi = np.repeat(_GGX_LO[None], n, 0), np.repeat(_GGX_HI[None], n, 0)
        if self._held is not None:
            lo[:, 3] = hi[:, 3] = self._held[texels]
        return lo, hi

    def _decode(self, theta):
        theta = _wrap_angle(self._clip(theta), 2)
        return {"alpha_u": np.exp(theta[:, 0]), "alpha_v": np.exp(theta[:, 1]),
                "angle": theta[:, 2], "eta": 1.0 + np.exp(theta[:, 3])}

    def _lobe(self, wi, wo, p):
        return ggx_lobe(wi, wo, p["alpha_u"], p["alpha_v"], p["angle"], p["eta"])

    def _fit_chunk(self, wi, wo, rho, w2, texels=slice(None)):
        """:meth:`AnalyticBaseline._fit_chunk` compiled, one texel at a time
        (:func:`fitter.baseline_kernels.ggx_grid_search`, :func:`~fitter.baseline_kernels.ggx_levenberg_marquardt`)."""
        theta = self._start[texels].copy()
        cold = np.isnan(theta).any(1)                      # each texel's search is its own
        if cold.any():
            cold = slice(None) if cold.all() else np.flatnonzero(cold)     # no copies for all
            cands = self._grid()
            p = self._decode(cands)
            gwi, gwo, grho, gw2 = _per_sample(*self._take(wi[:, cold], _texels(wo, cold), rho[:, cold],
                                                          w2[:, cold], self.grid_samples))
            theta[cold] = cands[kernels.ggx_grid_search(gwi, gwo, grho, gw2, p["alpha_u"], p["alpha_v"],
                                                        p["angle"], p["eta"])]
        lo, hi = self._bounds(texels, wi.shape[1])
        theta = np.clip(theta, lo, hi)      # a held η from the start
        return kernels.ggx_levenberg_marquardt(*_per_sample(*self._take(wi, wo, rho, w2, self.lm_samples)),
                                               theta, lo, hi, self.max_iter, self.tol)

    def to_material(self, height: int, width: int, grid: NDFGrid = DEFAULT_GRID,
                    log_step: float = 0.02) -> Material:
        """A material folder (tabulated GGX) for ``tabulated_microfacet``.

        Roughnesses are quantised on a log grid of step ``log_step`` (2%), and each
        distinct (α_u, α_v) pair is tabulated once; the fitted ψ is the texel's
        rotation. Unfitted texels get the first table and zero reflectance. k_s is held
        in [0, 1] like the fit's (:mod:`fitter.quality`): a k_s above 1 reflects more
        than the light at normal incidence.
        """
        m = self.maps(height, width)
        q = np.round(np.log(np.stack([m["alpha_u"], m["alpha_v"]], -1).clip(ALPHA_MIN)) / log_step)
        keys, index = np.unique(q.reshape(-1, 2), axis=0, return_inverse=True)
        alphas = np.exp(keys * log_step)
        tables = np.stack([grid.tabulate(analytic.make_ndf("ggx", au, av)) for au, av in alphas])
        return Material(grid=grid, ndf=tables, ndf_index=index.reshape(height, width),
                        rotation=m["angle"], ks=np.clip(m["ks"], 0.0, 1.0), eta=np.maximum(m["eta"], 1.0),
                        albedo=np.clip(m["albedo"], 0.0, 1.0),
                        provenance={"source": "baseline", "model": self.name,
                                    "alpha_log_step": log_step})
