"""What a fit could not determine, per texel, and the safe values it falls back to
(docs/fitting.md, "Fit quality"): k_s and a_d held in [0, 1], non-finite values
replaced, η at an end of its search range, texels with too few samples, and texels whose
model misses their own samples. The flags are the bits of
:data:`microfacet.material.FIT_FLAGS`; nothing is clipped without its flag."""
from __future__ import annotations

import numpy as np

from microfacet import ops
from microfacet.material import FIT_FLAGS, POOR_FIT

#: η closer than this (relative, in η − 1) to an end of ops.ETA_FIT_RANGE counts as "at the end".
_AT_BOUND = 1e-3


def eta_at_bound(eta) -> np.ndarray:
    """Where η (N,) ran to an end of ops.ETA_FIT_RANGE (in log(η − 1), within _AT_BOUND of
    the end): the data did not fix it (flag ``eta_at_bound``)."""
    lo, hi = np.log(np.asarray(ops.ETA_FIT_RANGE) - 1.0)
    t = np.log(np.maximum(np.asarray(eta, np.float64) - 1.0, 1e-12))
    return (t <= lo + _AT_BOUND * abs(lo)) | (t >= hi - _AT_BOUND * abs(hi))


def bounded_parameters(ks, albedo, eta, ok, residual=None):
    """k_s, a_d and η of N fitted texels made physical, with each texel's flags.

    Parameters
    ----------
    ks, albedo : ndarray, (N, 3)
        The fitted specular reflectance and diffuse albedo.
    eta : ndarray, (N,)
        The fitted index of refraction.
    ok : ndarray of bool, (N,)
        Which texels had enough samples to be fitted.
    residual : ndarray, (N,), optional
        The fit's relative residual on each texel's samples.

    Returns
    -------
    ks, albedo, eta : ndarray
        k_s and a_d in [0, 1], η ≥ 1, every value finite (a non-finite one becomes 0, η 1.5).
    flags : ndarray of int64, (N,)
        The bits of :data:`~microfacet.material.FIT_FLAGS`.
    """
    ks, albedo, eta = (np.asarray(a, np.float64) for a in (ks, albedo, eta))
    flags = np.zeros(len(eta), np.int64)
    bad = ~(np.isfinite(ks).all(1) & np.isfinite(albedo).all(1) & np.isfinite(eta))
    flags[bad] |= FIT_FLAGS["nonfinite"]
    ks, albedo = np.nan_to_num(ks, nan=0.0, posinf=1.0, neginf=0.0), np.nan_to_num(albedo, nan=0.0, posinf=1.0, neginf=0.0)
    eta = np.where(np.isfinite(eta), eta, 1.5)
    flags[(ks > 1.0).any(1)] |= FIT_FLAGS["ks_bounded"]
    flags[((albedo < 0.0) | (albedo > 1.0)).any(1)] |= FIT_FLAGS["albedo_bounded"]
    flags[eta_at_bound(eta)] |= FIT_FLAGS["eta_at_bound"]
    ok = np.asarray(ok, bool)
    flags[~ok] = FIT_FLAGS["no_fit"]
    if residual is not None:
        r = np.nan_to_num(np.asarray(residual, np.float64), nan=np.inf)
        flags[ok & (r > POOR_FIT)] |= FIT_FLAGS["poor_fit"]
    return np.clip(ks, 0.0, 1.0), np.clip(albedo, 0.0, 1.0), np.maximum(eta, 1.0), flags


def relative_residual(rho, valid, cos_i, fresnel, ndf, sigma, diffuse, ks) -> np.ndarray:
    """Per texel, the model's relative error on its own samples: RMS of ρ̂ − ρ over RMS
    of ρ, both weighted by n·i as the image radiance is, with
    ρ̂ = a_d/π + k_s F̂ D(h) / (4 σ(i) σ(o)) (docs/method.md §2).

    Parameters
    ----------
    rho : ndarray, (Q, N, 3)
        The BRDF samples.
    valid : ndarray of bool, (Q, N)
        Which samples count.
    cos_i, fresnel, ndf : ndarray, (Q, N)
        n·i, F̂(i·h; η) and D(h) at the samples.
    sigma : (ndarray, ndarray)
        σ(i) (Q, N) and σ(o) ((1, N) or (Q, N)).
    diffuse, ks : ndarray, (N, 3)
        a_d/π and k_s.
    """
    spec = ops.specular_brdf(1.0, fresnel, ndf, *sigma)
    pred = diffuse[None] + spec[..., None] * ks[None]
    w = np.where(valid, cos_i, 0.0)[..., None]
    num = np.sum((w * (pred - rho)) ** 2, axis=(0, 2))
    den = np.sum((w * rho) ** 2, axis=(0, 2))
    return np.sqrt(num / np.maximum(den, 1e-300))


def flag_counts(flags) -> dict[str, int]:
    """How many texels carry each flag (for the provenance, the CLI and the report)."""
    f = np.asarray(flags)
    return {name: int(np.count_nonzero(f & bit)) for name, bit in FIT_FLAGS.items()}
