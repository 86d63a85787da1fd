"""Analytic baselines fitted per texel to the same samples as the tabulated model
(docs/method.md §7): isotropic Ward, anisotropic Ward (Ward 1992) and anisotropic GGX.

Every baseline has the dichromatic form of docs/method.md §2 with an analytic specular lobe,

    ρ(i, o) = a_d/π + k_s · g(i, o; θ)          (per RGB channel; θ shared by channels)

- Ward (1992, eq. 5):  g = exp(−tan²θ_h (cos²φ_h/α_u² + sin²φ_h/α_v²))
                           / (4π α_u α_v √(cos θ_i cos θ_o)),
  with φ_h measured from a fitted tangent direction (angle ψ); isotropic: α_u = α_v.
  Written as D_Ward(h) cos³θ_h / (4 √(cos θ_i cos θ_o)) with D_Ward from
  :func:`microfacet.analytic.ward`, so the lobe is defined once.
- GGX: our microfacet model (docs/method.md §2) with the anisotropic GGX NDF turned by ψ
  and a Fresnel η (:class:`fitter.ggx_baseline.AnisotropicGGX`, on :class:`AnalyticBaseline`).

For a given θ the colours (a_d, k_s) are the closed-form solution of a 2 × 2 non-negative
least-squares problem per channel (variable projection); θ starts from a coarse grid
search and Levenberg–Marquardt (forward-difference Jacobians) refines it, batched over
texels for Ward, compiled per texel for GGX (:mod:`fitter.baseline_kernels`). The loss is
the squared error of ρ·cos θ_i, the image radiance up to the light's intensity and 1/r².

Samples follow :class:`fitter.samples.TexelSamples`: ``wi`` (Q, N, 3) towards the
lights, ``wo`` (N, 3) or per sample (Q, N, 3) towards the camera, ``rho`` (Q, N, 3), ``valid`` (Q, N), and
``rows``/``cols`` (N,) naming the texels.
"""
from __future__ import annotations

import numpy as np

from microfacet import ops
from microfacet.grid import rotate_z

from . import baseline_kernels as kernels

#: Bounds of the roughness during fitting (every baseline's).
ALPHA_MIN, ALPHA_MAX = 0.01, 1.5


def _unit(v):
    return v / np.maximum(np.sqrt(np.einsum("...i,...i->...", v, v)), 1e-12)[..., None]


def _texels(wo, sel):
    """The view directions of texels ``sel``: ``wo`` is (N, 3) for one camera, (Q, N, 3)
    with one per sample (several cameras)."""
    return wo[sel] if wo.ndim == 2 else wo[:, sel]


def half_vectors(wi, wo):
    """h = normalize(i + o) (docs/method.md §1); ``wo`` broadcasts against ``wi``."""
    return _unit(wi + wo)


# -- the analytic specular lobes g(i, o; θ) --------------------------------------------
def ward_lobe(wi, wo, alpha_u, alpha_v, angle):
    """Ward's (1992) anisotropic specular lobe without ρ_s; (Q, N) for per-texel (N,)
    parameters. Zero below the horizon."""
    h = half_vectors(wi, wo)
    hl = rotate_z(h, -angle)                    # into the lobe's frame (tangent at ψ)
    ci = np.clip(wi[..., 2], 0.0, 1.0)
    co = np.clip(np.broadcast_to(wo, wi.shape)[..., 2], 0.0, 1.0)
    g = ops.ward_specular(ops.NP, hl[..., 0], hl[..., 1], hl[..., 2], ci, co, alpha_u, alpha_v)
    return np.where((ci > 0) & (co > 0) & (hl[..., 2] > 0), g, 0.0)


# -- the fit: variable projection + grid search + batched Levenberg–Marquardt ------------
def _solve_colours(g, rho, w2):
    """Per texel and channel, min Σ_q w² (d + k g − ρ)² over d ∈ [0, 1/π], k ≥ 0.

    ``g`` (Q, N), ``rho`` (Q, N, 3), ``w2`` (Q, N) (zero for invalid samples).
    Returns the albedo a_d = π d (N, 3), k_s (N, 3) and the weighted RSS (N,).
    """
    albedo, ks, rss, _ = kernels.solve_colours(*(np.ascontiguousarray(a, np.float64) for a in (g, rho, w2)), False)
    return albedo, ks, rss


def _per_sample(wi, wo, rho, w2):
    """Samples as the compiled kernels take them: float64, ``wo`` (Q, N, 3) (a broadcast
    view for one camera)."""
    wi = np.ascontiguousarray(wi, np.float64)
    return (wi, np.broadcast_to(np.asarray(wo, np.float64), wi.shape), np.ascontiguousarray(rho, np.float64),
            np.ascontiguousarray(w2, np.float64))


def _weights(samples):
    """w² = cos²θ_i on valid samples: the loss is on ρ cos θ_i (image radiance)."""
    c = np.clip(samples.wi[..., 2], 0.0, 1.0)
    valid = np.asarray(samples.valid, bool) & np.isfinite(samples.rho).all(-1)
    return np.where(valid, c * c, 0.0), valid


class AnalyticBaseline:
    """A dichromatic BRDF with an analytic lobe, fitted per texel (scikit-learn style).

    ``fit(samples)`` sets ``params_`` (dict of per-texel arrays: albedo (N, 3), ks
    (N, 3) and the lobe's parameters) and ``rss_``; ``predict(wi, wo)`` returns ρ
    (Q, N, 3) for the fitted texels.
    """

    name = "baseline"
    #: names of the nonlinear parameters θ, in the fit's unconstrained coordinates
    theta_names: tuple[str, ...] = ()

    def __init__(self, max_iter: int = 30, chunk: int = 1024, grid_samples: int = 64,
                 lm_samples: int = 256, tol: float = 1e-6):
        self.max_iter = max_iter
        self.chunk = chunk
        self.grid_samples = grid_samples
        self.lm_samples = lm_samples
        self.tol = tol

    # subclasses: candidate grid, θ → lobe parameters, lobe evaluation
    def _grid(self) -> np.ndarray:
        raise NotImplementedError

    def _decode(self, theta) -> dict:
        raise NotImplementedError

    def _lobe(self, wi, wo, p) -> np.ndarray:
        raise NotImplementedError

    def _clip(self, theta):
        return theta

    # -- fitting ------------------------------------------------------------------------
    def _rss(self, wi, wo, rho, w2, theta):
        return _solve_colours(self._lobe(wi, wo, self._decode(theta)), rho, w2)

    def _residuals(self, wi, wo, rho, w2, theta):
        g = self._lobe(wi, wo, self._decode(theta))
        _, _, rss, r = kernels.solve_colours(*(np.ascontiguousarray(a, np.float64) for a in (g, rho, w2)), True)
        return r.reshape(len(theta), -1), rss

    @staticmethod
    def _subset(wi, rho, w2, k):
        """Per texel, ``k`` samples: the brightest k/2 (where the lobe is) and an even
        spread of the rest; None if there are no more than k."""
        q = wi.shape[0]
        if q <= k:
            return None
        y = np.where(w2 > 0, np.sqrt(w2) * rho.mean(-1), -np.inf)
        # the k/2 brightest, brightest first: a partition, then a sort of those only
        part = np.argpartition(-y, k // 2 - 1, axis=0)[: k // 2]
        top = np.take_along_axis(part, np.argsort(-np.take_along_axis(y, part, 0), axis=0), 0)   # (k/2, N)
        spread = np.linspace(0, q - 1, k - k // 2).astype(int)
        return np.concatenate([top, np.broadcast_to(spread[:, None], (len(spread), y.shape[1]))])

    @classmethod
    def _take(cls, wi, wo, rho, w2, k):
        """``k`` samples per texel (:meth:`_subset`); ``wo`` follows where it is per sample."""
        idx = cls._subset(wi, rho, w2, k)
        if idx is None:
            return wi, wo, rho, w2
        wo = wo if wo.ndim == 2 else kernels.take_rows(np.asarray(wo, np.float64), idx)
        return (kernels.take_rows(np.asarray(wi, np.float64), idx), wo,
                kernels.take_rows(np.asarray(rho, np.float64), idx),
                kernels.take_rows(np.asarray(w2, np.float64)[..., None], idx)[..., 0])

    def _fit_chunk(self, wi, wo, rho, w2, texels=slice(None)):
        """Coarse grid search on ``grid_samples`` samples per texel, then LM on
        ``lm_samples`` (the colours are solved on all samples afterwards); ``texels``:
        the chunk's slice of the fit's texels."""
        n = wi.shape[1]
        gwi, gwo, grho, gw2 = self._take(wi, wo, rho, w2, self.grid_samples)
        cands = self._grid()
        best = np.full(n, np.inf)
        theta = np.repeat(cands[:1], n, axis=0)
        for c in cands:            # loop over candidates, vectorised over texels
            rss = self._rss(gwi, gwo, grho, gw2, np.repeat(c[None], n, axis=0))[2]
            better = rss < best
            best = np.where(better, rss, best)
            theta[better] = c
        lwi, lwo, lrho, lw2 = self._take(wi, wo, rho, w2, self.lm_samples)
        return self._levenberg_marquardt(lwi, lwo, lrho, lw2, theta)

    def _levenberg_marquardt(self, wi, wo, rho, w2, theta):
        """Batched LM on the variable-projected residuals; texels that have converged
        (relative RSS decrease < ``tol``, or a step that keeps failing) drop out."""
        n, p = theta.shape
        lam = np.full(n, 1e-2)
        r, rss = self._residuals(wi, wo, rho, w2, theta)
        active = np.ones(n, bool)
        eps = 1e-4
        for _ in range(self.max_iter):
            a_idx = np.flatnonzero(active)
            if a_idx.size == 0:
                break
            awi, awo, arho, aw2 = wi[:, a_idx], _texels(wo, a_idx), rho[:, a_idx], w2[:, a_idx]
            th, ra = theta[a_idx], r[a_idx]
            jac = np.empty(ra.shape + (p,))
            for j in range(p):     # forward differences, one parameter at a time
                t = th.copy()
                t[:, j] += eps
                jac[..., j] = (self._residuals(awi, awo, arho, aw2, t)[0] - ra) / eps
            jtj = np.einsum("nmi,nmj->nij", jac, jac)
            jtr = np.einsum("nmi,nm->ni", jac, ra)
            diag = np.einsum("nii->ni", jtj)
            la = lam[a_idx]
            a = jtj + la[:, None, None] * (np.eye(p)[None] * (diag[:, :, None] + 1e-9))
            step = -np.linalg.solve(a, jtr[..., None])[..., 0]
            trial = self._clip(th + step)
            r_new, rss_new = self._residuals(awi, awo, arho, aw2, trial)
            old = rss[a_idx]
            better = rss_new < old
            theta[a_idx] = np.where(better[:, None], trial, th)
            r[a_idx] = np.where(better[:, None], r_new, ra)
            rss[a_idx] = np.where(better, rss_new, old)
            lam[a_idx] = np.clip(np.where(better, la / 3.0, la * 4.0), 1e-7, 1e7)
            done = (better & (old - rss_new <= self.tol * np.maximum(old, 1e-300))) | (lam[a_idx] >= 1e6)
            active[a_idx[done]] = False
        return theta

    def fit(self, samples) -> "AnalyticBaseline":
        """Fit every texel of ``samples`` (a :class:`fitter.samples.TexelSamples`)."""
        wi = np.asarray(samples.wi, np.float64)
        wo = np.asarray(samples.wo, np.float64)
        rho = np.nan_to_num(np.asarray(samples.rho, np.float64))
        w2, _ = _weights(samples)
        n = wi.shape[1]
        thetas, albedo, ks, rss = [], [], [], []
        for a in range(0, n, self.chunk):   # bounded memory for any texel count
            s = slice(a, a + self.chunk)
            theta = self._fit_chunk(wi[:, s], _texels(wo, s), rho[:, s], w2[:, s], s)
            al, k, r = self._rss(wi[:, s], _texels(wo, s), rho[:, s], w2[:, s], theta)   # colours on all samples
            thetas.append(theta), albedo.append(al), ks.append(k), rss.append(r)
        theta = np.concatenate(thetas) if thetas else np.zeros((0, len(self.theta_names)))
        self.theta_ = theta
        self.params_ = dict(self._decode(theta), albedo=np.concatenate(albedo),
                            ks=np.concatenate(ks))
        self.rss_ = np.concatenate(rss)
        self.rows_ = np.asarray(samples.rows)
        self.cols_ = np.asarray(samples.cols)
        return self

    @classmethod
    def merge(cls, parts: list["AnalyticBaseline"]) -> "AnalyticBaseline":
        """One model from models fitted to disjoint chunks of texels (in order)."""
        out = cls(parts[0].max_iter, parts[0].chunk, parts[0].grid_samples, parts[0].lm_samples, parts[0].tol)
        out.theta_ = np.concatenate([p.theta_ for p in parts])
        out.params_ = {k: np.concatenate([p.params_[k] for p in parts]) for k in parts[0].params_}
        out.rss_ = np.concatenate([p.rss_ for p in parts])
        out.rows_ = np.concatenate([p.rows_ for p in parts])
        out.cols_ = np.concatenate([p.cols_ for p in parts])
        return out

    def specular(self, wi, wo, texels=None) -> np.ndarray:
        """The fitted lobe g (Q, N) without k_s (of the fitted texels ``texels``, indices
        into them; default all)."""
        p = self._params(texels)
        return self._lobe(np.asarray(wi, np.float64), np.asarray(wo, np.float64), p)

    def predict(self, wi, wo, texels=None) -> np.ndarray:
        """ρ (Q, N, 3) of the fitted texels (``texels``: N indices into them; default
        all) for directions ``wi`` (Q, N, 3), ``wo`` (N, 3) or (Q, N, 3) in the texel
        frame; zero below the horizon."""
        wi = np.asarray(wi, np.float64)
        wo = np.broadcast_to(np.asarray(wo, np.float64), wi.shape)
        p = self._params(texels)
        g = self._lobe(wi, wo, p)
        up = (wi[..., 2] > 0) & (wo[..., 2] > 0)
        f = p["albedo"][None] / np.pi + p["ks"][None] * g[..., None]
        return np.where(up[..., None], f, 0.0)

    def _params(self, texels):
        return self.params_ if texels is None else {k: v[texels] for k, v in self.params_.items()}

    def maps(self, height: int, width: int) -> dict[str, np.ndarray]:
        """The per-texel parameters as (H, W, ...) maps (texels not fitted: zero)."""
        out = {}
        for k, v in self.params_.items():
            m = np.zeros((height, width) + v.shape[1:], np.float64)
            m[self.rows_, self.cols_] = v
            out[k] = m
        return out


def _log_alphas(n):
    return np.linspace(np.log(0.02), np.log(0.9), n)


class IsotropicWard(AnalyticBaseline):
    """Isotropic Ward (1992): one roughness α per texel."""

    name = "ward_iso"
    theta_names = ("log_alpha",)

    def _grid(self):
        return _log_alphas(16)[:, None]

    def _clip(self, theta):
        return np.clip(theta, np.log(ALPHA_MIN), np.log(ALPHA_MAX))

    def _decode(self, theta):
        a = np.exp(np.clip(theta[:, 0], np.log(ALPHA_MIN), np.log(ALPHA_MAX)))
        return {"alpha_u": a, "alpha_v": a.copy(), "angle": np.zeros_like(a)}

    def _lobe(self, wi, wo, p):
        return ward_lobe(wi, wo, p["alpha_u"], p["alpha_v"], p["angle"])


def _anisotropic_grid(n_alpha=8, n_angle=12):
    """(log α_u, log α_v, ψ) candidates: α_u ≥ α_v and ψ ∈ [0, π) cover every lobe
    (swapping the axes is a quarter turn); isotropic pairs need one angle only."""
    la = _log_alphas(n_alpha)
    out = []
    for i, lu in enumerate(la):
        for lv in la[: i + 1]:
            for psi in (np.arange(n_angle) * np.pi / n_angle if lv < lu else [0.0]):
                out.append((lu, lv, psi))
    return np.array(out)


def _wrap_angle(theta, col):
    theta = theta.copy()
    theta[:, col] = np.mod(theta[:, col], np.pi)   # the lobes are symmetric under h → −h
    return theta


class AnisotropicWard(AnalyticBaseline):
    """Anisotropic Ward (1992) with a fitted tangent rotation ψ per texel."""

    name = "ward_aniso"
    theta_names = ("log_alpha_u", "log_alpha_v", "angle")

    def _grid(self):
        return _anisotropic_grid()

    def _clip(self, theta):
        theta = theta.copy()
        theta[:, :2] = np.clip(theta[:, :2], np.log(ALPHA_MIN), np.log(ALPHA_MAX))
        return theta

    def _decode(self, theta):
        theta = _wrap_angle(self._clip(theta), 2)
        return {"alpha_u": np.exp(theta[:, 0]), "alpha_v": np.exp(theta[:, 1]),
                "angle": theta[:, 2]}

    def _lobe(self, wi, wo, p):
        return ward_lobe(wi, wo, p["alpha_u"], p["alpha_v"], p["angle"])
