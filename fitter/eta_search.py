"""The η of the partial fit: a grid search and its conservative rule (docs/method.md §5.7).

η is searched over ops.ETA_FIT_RANGE = [1.2, 20] (log-spaced in η − 1) for the largest η
within ETA_TOLERANCE of the best misfit above the noise floor (:func:`conservative_eta`,
:func:`fitter.prior.noise_misfit`). The misfit of an η is that of the shape prior
(:mod:`fitter.prior`) to E = P / F̂(η): with one fixed view, η is identified only
through the prior's shape, so the rule takes the weakest grazing rise the data allow (a
false rise grows without bound towards grazing angles, a missing one is bounded). For a
sample of one material, ``fit --pool-eta`` pools η over its texels instead
(:mod:`fitter.eta_pool`, from the misfits on the common grid :func:`eta_candidates`).
"""
from __future__ import annotations

import numpy as np

from microfacet import ops

from .baseline_kernels import fresnel_at_samples

#: The η search range (F̂ is almost flat beyond 20; see ops.ETA_FIT_RANGE for the floor).
ETA_LOW, ETA_HIGH = ops.ETA_FIT_RANGE
#: η search: the largest η whose misfit exceeds the smallest by at most this fraction
#: of the smallest's excess over the noise floor (:func:`conservative_eta`). With one
#: view, η is identified only through the prior's shape (:mod:`fitter.prior`), so where
#: the prior does not fit exactly the misfit is flat over a wide range of η; the largest
#: such η is the weakest grazing rise the data allow. A false rise grows without bound
#: towards grazing angles (F̂ → 1 / F(1; η)), a missing one is bounded. Where the prior
#: fits (a microfacet material), the minimum is sharp and this is the best-fitting η.
ETA_TOLERANCE = 0.1


def eta_candidates(n: int = 16) -> np.ndarray:
    """η values of the grid search: log-spaced in η − 1 over [ETA_LOW − 1, ETA_HIGH − 1]."""
    return 1.0 + np.geomspace(ETA_LOW - 1.0, ETA_HIGH - 1.0, n)


def conservative_eta(t, res, tol: float, floor=0.0, refine: bool = True) -> np.ndarray:
    """Per texel, the largest t (rows ascending, (K, N)) up to which the misfit ``res``
    (K, N) stays within ``tol`` × (its smallest − ``floor``) of its smallest, going up
    from the minimum. ``floor`` (N,) is the part of the misfit that noise explains: under
    noise the tolerance shrinks to the best fit, so noise does not move η. With
    ``refine``: the crossing of the tolerance level between that row and the next, by
    linear interpolation; with no tolerance left, a parabola through the minimum."""
    cols = np.arange(t.shape[1])
    rows = np.arange(len(t))[:, None]
    kmin = np.argmin(res, 0)
    best = res[kmin, cols]
    level = best + tol * np.maximum(best - floor, 0.0)
    above = (res > level) & (rows > kmin)
    k = np.where(above.any(0), np.argmax(above, 0), len(t)) - 1
    if not refine:
        return t[k, cols]
    dt = t[1] - t[0]
    kp = np.clip(kmin, 1, len(t) - 2)
    r0, r1, r2 = (res[kp + d, cols] for d in (-1, 0, 1))
    denom = r0 - 2 * r1 + r2
    frac = np.where(denom > 0, 0.5 * (r0 - r2) / np.where(denom > 0, denom, 1.0), 0.0)
    at_min = t[kp, cols] + np.clip(frac, -1.0, 1.0) * dt
    kn = np.minimum(k + 1, len(t) - 1)
    rk, rn = res[k, cols], res[kn, cols]
    cross = np.where(rn > rk, np.clip((level - rk) / np.where(rn > rk, rn - rk, 1.0), 0.0, 1.0), 0.0)
    beyond = t[k, cols] + np.where(kn > k, cross, 0.0) * dt
    return np.where(level > best, beyond, at_min)


def prior_misfits(misfit, cos_d, p, t) -> np.ndarray:
    """Misfit of the prior for η = 1 + exp(t), t (K, N) per texel: (K, N). ``misfit``
    maps E = P / F̂(cos θ_d; η) (Q, N) to the prior's misfit (N,)."""
    res = np.empty(t.shape)
    for k in range(len(t)):
        fres = fresnel_at_samples(cos_d, 1.0 + np.exp(t[k]))
        res[k] = misfit(p / fres)
    return res


def search_eta(misfit, cos_d, p, eta, floor, n_eta: int = 16, tolerance: float = ETA_TOLERANCE,
               coarse: bool = True) -> np.ndarray:
    """η per texel (N,): the largest η for which E = P / F̂(η) is explained by the prior
    to within ``tolerance`` of the best misfit above the noise ``floor`` (N,)
    (:func:`fitter.prior.noise_misfit`; :func:`conservative_eta`). ``p`` (Q, N) is P at
    the samples, ``cos_d`` (Q, N) their cos θ_d, ``misfit`` as in :func:`prior_misfits`.
    With ``coarse``: a log-spaced grid of ``n_eta`` values over [ETA_LOW, ETA_HIGH], then
    9 values spanning the chosen one's neighbours; otherwise 9 values around the current
    ``eta`` (N,)."""
    n = p.shape[1]
    t_coarse = np.log(eta_candidates(n_eta) - 1.0)
    step = t_coarse[1] - t_coarse[0]
    centre = np.log(eta - 1.0)
    if coarse:
        t = np.repeat(t_coarse[:, None], n, 1)
        res = prior_misfits(misfit, cos_d, p, t)
        centre = conservative_eta(t, res, tolerance, floor, refine=False)
    t = centre[None] + np.linspace(-step, step, 9)[:, None]
    res = prior_misfits(misfit, cos_d, p, t)
    return np.clip(1.0 + np.exp(conservative_eta(t, res, tolerance, floor)), ETA_LOW, ETA_HIGH)
