"""Analytic NDFs, to tabulate as ground truth and as baselines (docs/method.md §7).

Each function maps unit half vectors ``h`` (..., 3) in the texel frame to D(h), with the
normalisation ∫ D (h·n) dω = 1 holding analytically (GGX, Beckmann, the sheared satin
lobes) or after :meth:`NDFGrid.normalise` (Ward's form, velvet).
"""
from __future__ import annotations

import numpy as np

from . import ops

#: Names accepted by :func:`make_ndf` (and ``fit-material tabulate --ndf``).
NDF_KINDS = ("ggx", "beckmann", "ward", "satin2", "velvet")


def _slopes(h):
    """Microfacet slopes (−h_x/h_z, −h_y/h_z) and cos θ_h, safe at the horizon."""
    cz = np.maximum(h[..., 2], 1e-9)
    return -h[..., 0] / cz, -h[..., 1] / cz, cz


def ggx_slope_density(sx, sy, alpha_u, alpha_v):
    """Anisotropic GGX distribution of slopes P22 (Walter et al. 2007; Heitz 2014 eq. 80)."""
    r2 = (sx / alpha_u) ** 2 + (sy / alpha_v) ** 2
    return 1.0 / (np.pi * alpha_u * alpha_v * (1.0 + r2) ** 2)


def ggx(h, alpha_u, alpha_v):
    """Anisotropic GGX / Trowbridge-Reitz NDF, D = P22(slopes) / cos⁴θ_h."""
    sx, sy, cz = _slopes(h)
    return np.where(h[..., 2] > 0, ggx_slope_density(sx, sy, alpha_u, alpha_v) / cz**4, 0.0)


def beckmann(h, alpha_u, alpha_v):
    """Anisotropic Beckmann NDF (Heitz 2014 eq. 79)."""
    sx, sy, cz = _slopes(h)
    p22 = np.exp(-(sx / alpha_u) ** 2 - (sy / alpha_v) ** 2) / (np.pi * alpha_u * alpha_v)
    return np.where(h[..., 2] > 0, p22 / cz**4, 0.0)


def ward(h, alpha_u, alpha_v):
    """The NDF implied by Ward's (1992) anisotropic Gaussian lobe,
    exp(−tan²θ_h (cos²φ/α_u² + sin²φ/α_v²)) / cos³θ_h, normalised numerically.

    It differs from Beckmann by one factor of cos θ_h; isotropic when α_u = α_v.
    """
    d = ops.ward_half_vector_density(ops.NP, h[..., 0], h[..., 1], h[..., 2], alpha_u, alpha_v)
    return np.where(h[..., 2] > 0, d, 0.0)


def satin2(h, alpha_u, alpha_v, tilt=0.35, azimuths_deg=(0.0, 105.0), weights=(0.6, 0.4)):
    """Two elongated GGX lobes tilted off the normal at two azimuths: warp and weft
    threads of a satin or twill. Each lobe is a sheared GGX slope distribution
    centred on slope ``tilt`` along its azimuth, elongated (α_u) across it.

    A sheared slope density still integrates to one, so this is normalised exactly.
    No single-lobe analytic model here can express it.
    """
    sx, sy, cz = _slopes(h)
    d = 0.0
    for az, w in zip(np.radians(azimuths_deg), weights):
        c, s = np.cos(az), np.sin(az)
        along = c * sx + s * sy - tilt
        across = -s * sx + c * sy
        d = d + w * ggx_slope_density(along, across, alpha_v, alpha_u)
    return np.where(h[..., 2] > 0, d / cz**4, 0.0)


def velvet(h, alpha_u, alpha_v):
    """Velvet-like NDF that rises towards grazing angles: the "inverted Gaussian" of
    Ashikhmin, Premože and Shirley (2000), 1 + 4 exp(−cot²θ_h / α²) / sin⁴θ_h, made
    anisotropic with α² = 1 / (cos²φ/α_u² + sin²φ/α_v²); normalised numerically."""
    cz = np.clip(h[..., 2], 0.0, 1.0)
    s2 = np.maximum(1.0 - cz * cz, 1e-12)
    r2 = np.maximum(h[..., 0] ** 2 + h[..., 1] ** 2, 1e-30)
    inv_a2 = (h[..., 0] ** 2 / alpha_u**2 + h[..., 1] ** 2 / alpha_v**2) / r2
    d = (1.0 + 4.0 * np.exp(-(cz * cz / s2) * inv_a2) / (s2 * s2)) / np.pi
    return np.where(h[..., 2] > 0, d, 0.0)


def make_ndf(kind: str, alpha_u: float, alpha_v: float | None = None):
    """The NDF ``kind`` (one of :data:`NDF_KINDS`) as a function of h."""
    alpha_v = alpha_u if alpha_v is None else alpha_v
    if not (alpha_u > 0 and alpha_v > 0):
        raise ValueError(f"roughness must be positive, got alpha_u={alpha_u}, alpha_v={alpha_v}")
    funcs = {"ggx": ggx, "beckmann": beckmann, "ward": ward, "satin2": satin2, "velvet": velvet}
    if kind not in funcs:
        raise ValueError(f"unknown NDF {kind!r}; choose from {', '.join(NDF_KINDS)}")
    f = funcs[kind]
    return lambda h: f(h, alpha_u, alpha_v)


def ggx_lambda(k, alpha_u, alpha_v):
    """Smith Λ for anisotropic GGX (Heitz 2014 eq. 86); σ(k) = (k·n)(1 + Λ(k))."""
    cz = np.clip(k[..., 2], 1e-12, 1.0)
    a2_tan2 = (k[..., 0] ** 2 * alpha_u**2 + k[..., 1] ** 2 * alpha_v**2) / (cz * cz)
    return 0.5 * (-1.0 + np.sqrt(1.0 + a2_tan2))
