"""The η of a texel: the best fit of the shape prior over a grid of η (docs/method.md §5.7).

η is searched over ops.ETA_FIT_RANGE = [1.2, 20], log-spaced in η − 1: the misfit of an
η is that of the shape prior (:mod:`fitter.prior`) to E = P / F̂(η), and the texel takes
the η of the smallest misfit, refined by a parabola through it and its neighbours.

With one fixed view this minimum is decided by the prior's shape, not by the data
(docs/method.md §4): each light gives the texel one half vector, so F̂ and D are
confounded bin by bin. The fit therefore pools η over the texels of one material by
default (:mod:`fitter.eta_pool`, which sums these misfits on the common grid
:func:`eta_candidates`); the per-texel η is its first pass and an option.
"""
from __future__ import annotations

import numpy as np

from microfacet import ops

#: The η search range (F̂ is almost flat beyond 20; see ops.ETA_FIT_RANGE for the floor).
ETA_LOW, ETA_HIGH = ops.ETA_FIT_RANGE


def eta_candidates(n: int = 16) -> np.ndarray:
    """η values of the grid search: log-spaced in η − 1 over [ETA_LOW − 1, ETA_HIGH − 1]."""
    return 1.0 + np.geomspace(ETA_LOW - 1.0, ETA_HIGH - 1.0, n)


def best_t(t, res) -> np.ndarray:
    """Per texel, the t (rows ascending and equally spaced, (K, N)) of the smallest misfit
    ``res`` (K, N), refined by a parabola through it and its neighbours (held within one
    step; at an end of the grid the end itself)."""
    cols = np.arange(t.shape[1])
    kmin = np.argmin(res, 0)
    kp = np.clip(kmin, 1, len(t) - 2)
    r0, r1, r2 = (res[kp + d, cols] for d in (-1, 0, 1))
    denom = r0 - 2 * r1 + r2
    frac = np.where(denom > 0, 0.5 * (r0 - r2) / np.where(denom > 0, denom, 1.0), 0.0)
    refined = t[kp, cols] + np.clip(frac, -1.0, 1.0) * (t[1] - t[0])
    at_end = (kmin == 0) | (kmin == len(t) - 1)
    return np.where(at_end, t[kmin, cols], refined)


def prior_misfits(misfit, cos_d, p, t) -> np.ndarray:
    """Misfit of the prior for η = 1 + exp(t), t (K, N) per texel: (K, N). ``misfit``
    maps E = P / F̂(cos θ_d; η) (Q, N) to the prior's misfit (N,)."""
    res = np.empty(t.shape)
    for k in range(len(t)):
        fres = ops.fresnel_normalised(ops.NP, cos_d, 1.0 + np.exp(t[k])[None])
        res[k] = misfit(p / fres)
    return res


def search_eta(misfit, cos_d, p, eta, n_eta: int = 16, coarse: bool = True) -> np.ndarray:
    """η per texel (N,) of the best misfit of the prior to E = P / F̂(η). ``p`` (Q, N) is
    P at the samples, ``cos_d`` (Q, N) their cos θ_d, ``misfit`` as in
    :func:`prior_misfits`. With ``coarse``: a log-spaced grid of ``n_eta`` values over
    [ETA_LOW, ETA_HIGH], then 9 values spanning the best one's neighbours; otherwise 9
    values around the current ``eta`` (N,)."""
    n = p.shape[1]
    t_coarse = np.log(eta_candidates(n_eta) - 1.0)
    step = t_coarse[1] - t_coarse[0]
    centre = np.log(eta - 1.0)
    if coarse:
        t = np.repeat(t_coarse[:, None], n, 1)
        kmin = np.argmin(prior_misfits(misfit, cos_d, p, t), 0)
        centre = t_coarse[kmin]
    t = centre[None] + np.linspace(-step, step, 9)[:, None]
    res = prior_misfits(misfit, cos_d, p, t)
    return np.clip(1.0 + np.exp(best_t(t, res)), ETA_LOW, ETA_HIGH)
