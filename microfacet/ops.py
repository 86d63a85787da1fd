"""The model's formulas, written once for both numpy and Dr.Jit.

Every function takes an array namespace ``xp`` first: :data:`NP` for numpy (the fitter,
the rig's reference evaluation, the tests) or the Dr.Jit namespace that
:mod:`mitsuba_plugin` builds (the renderer). Only the operations listed on
:class:`NumpyOps` are used, so the two stay identical by construction.
"""
from __future__ import annotations

import math

import numpy as np

HALF_PI = 0.5 * math.pi
TWO_PI = 2.0 * math.pi
INV_PI = 1.0 / math.pi

#: Rec. 709 luminance of linear RGB: the one channel the NDF is fitted in (docs/method.md §5.3)
#: and the weight of the diffuse/specular sampling mixture.
LUMINANCE = np.array([0.2126, 0.7152, 0.0722])

#: Smallest index of refraction the Fresnel term accepts (F(1; η) → 0 as η → 1).
ETA_FLOOR = 1.001

#: The range fits search for η. Below about 1.2 the normalised Fresnel F̂ = F/F(1; η)
#: rises by orders of magnitude towards grazing (F̂(0.2) ≈ 550 at η = 1.001), angles a
#: single fixed view barely constrains, so a fit could exploit it on the observed angles
#: and explode in novel views. Real dielectrics have η ≥ 1.3; metals behave as large η.
ETA_FIT_RANGE = (1.2, 20.0)


class NumpyOps:
    """The array operations the formulas use, with numpy."""

    sqrt = staticmethod(np.sqrt)
    atan2 = staticmethod(np.arctan2)
    maximum = staticmethod(np.maximum)
    minimum = staticmethod(np.minimum)
    floor = staticmethod(np.floor)
    power = staticmethod(np.power)
    select = staticmethod(np.where)
    abs = staticmethod(np.abs)
    exp = staticmethod(np.exp)

    @staticmethod
    def to_int(x):
        return np.asarray(x).astype(np.int64)

    @staticmethod
    def clip(x, lo, hi):
        return np.clip(x, lo, hi)


NP = NumpyOps()


# -- the NDF grid (docs/method.md §3) ---------------------------------------------------------
def polar_angles(xp, x, y, z):
    """(θ, φ) of unit vectors, φ in [0, 2π). atan2 keeps θ accurate near the pole."""
    theta = xp.atan2(xp.sqrt(xp.maximum(x * x + y * y, 0.0)), z)
    phi = xp.atan2(y, x)
    phi = xp.select(phi < 0.0, phi + TWO_PI, phi)
    return theta, phi


def grid_coords(xp, x, y, z, n_theta, n_phi, warp_exponent):
    """Continuous grid coordinates (ring, azimuth) of a direction; centres are integers."""
    theta, phi = polar_angles(xp, x, y, z)
    u = warp_inverse(xp, xp.clip(theta * (1.0 / HALF_PI), 0.0, 1.0), warp_exponent)
    return u * n_theta - 0.5, phi * (n_phi / TWO_PI) - 0.5


def warp_inverse(xp, t, warp_exponent):
    """u = t^(1/p) for t = θ/(π/2); the common exponents avoid a pow in the renderer."""
    if warp_exponent == 1.0:
        return t
    if warp_exponent == 2.0:
        return xp.sqrt(t)
    return xp.power(t, 1.0 / warp_exponent)


def bin_index(xp, x, y, z, n_theta, n_phi, warp_exponent):
    """Flat index (ring * n_phi + azimuth) of the bin containing a direction."""
    fu, fv = grid_coords(xp, x, y, z, n_theta, n_phi, warp_exponent)
    i = xp.clip(xp.to_int(xp.floor(fu + 0.5)), 0, n_theta - 1)
    j = xp.clip(xp.to_int(xp.floor(fv + 0.5)), 0, n_phi - 1)
    return i * n_phi + j


def bilinear_stencil(xp, fu, fv, n_theta, n_phi):
    """Flat indices and weights of the four table entries around (fu, fv).

    Clamped in the ring direction, periodic in azimuth.
    """
    fu = xp.clip(fu, 0.0, n_theta - 1.0)
    i0 = xp.minimum(xp.to_int(xp.floor(fu)), n_theta - 2)
    t = fu - i0
    j0f = xp.floor(fv)
    s = fv - j0f
    j0 = xp.to_int(j0f)
    j0 = xp.select(j0 < 0, j0 + n_phi, j0)
    j1 = xp.select(j0 + 1 >= n_phi, j0 + 1 - n_phi, j0 + 1)
    r0 = i0 * n_phi
    r1 = r0 + n_phi
    idx = (r0 + j0, r0 + j1, r1 + j0, r1 + j1)
    w = ((1.0 - t) * (1.0 - s), (1.0 - t) * s, t * (1.0 - s), t * s)
    return idx, w


# -- Fresnel (docs/method.md §2) --------------------------------------------------------------
def fresnel_dielectric(xp, cos_theta, eta):
    """Unpolarised Fresnel reflectance of a dielectric of real index ``eta`` ≥ 1, lit
    from outside at angle θ (Cook and Torrance 1982, eq. 8)."""
    c = xp.clip(cos_theta, 0.0, 1.0)
    g = xp.sqrt(xp.maximum(eta * eta - 1.0 + c * c, 0.0))
    a = (g - c) / (g + c)
    b = (c * (g + c) - 1.0) / (c * (g - c) + 1.0)
    return 0.5 * a * a * (1.0 + b * b)


def fresnel_normalised(xp, cos_theta, eta):
    """F̂(cos θ_d; η) = F(cos θ_d; η) / F(1; η): 1 at normal incidence (docs/method.md §2).

    η is clamped to :data:`ETA_FLOOR`. The rise towards grazing is largest as η → 1 and
    vanishes as η → ∞.
    """
    eta = xp.maximum(eta, ETA_FLOOR)
    f0 = (eta - 1.0) / (eta + 1.0)
    return fresnel_dielectric(xp, cos_theta, eta) / (f0 * f0)


# -- the BRDF (docs/method.md §2) ----------------------------------------------------------
def specular_brdf(ks, fresnel_hat, ndf, sigma_i, sigma_o):
    """k_s F̂ D / (4 σ(i) σ(o)): the microfacet term, with G1(k) = (k·n)/σ(k) folded in."""
    return ks * fresnel_hat * ndf / (4.0 * sigma_i * sigma_o)


def diffuse_brdf(albedo):
    return albedo * INV_PI


# -- Ward's (1992) anisotropic lobe (the baseline, docs/method.md §7) ---------------------------
def _ward_gaussian(xp, hx, hy, hz, alpha_u, alpha_v):
    """exp(−tan²θ_h (cos²φ_h/α_u² + sin²φ_h/α_v²)) / (π α_u α_v); h in the lobe's frame."""
    hz = xp.maximum(hz, 1e-9)
    e = ((hx / alpha_u) ** 2 + (hy / alpha_v) ** 2) / (hz * hz)
    return xp.exp(-e) * (INV_PI / (alpha_u * alpha_v))


def ward_half_vector_density(xp, hx, hy, hz, alpha_u, alpha_v):
    """Ward's density of half vectors, the Gaussian / cos³θ_h (Ward 1992, eq. 5a; Walter
    2005): a pdf over solid angle. It is also the NDF Ward's lobe implies (up to
    normalisation; it differs from Beckmann by one factor of cos θ_h)."""
    c = xp.maximum(hz, 1e-9)
    return _ward_gaussian(xp, hx, hy, hz, alpha_u, alpha_v) / (c * c * c)


def ward_specular(xp, hx, hy, hz, cos_i, cos_o, alpha_u, alpha_v):
    """Ward's specular lobe without ρ_s: the Gaussian / (4 √(cos θ_i cos θ_o)) (Ward 1992,
    eq. 5a)."""
    return _ward_gaussian(xp, hx, hy, hz, alpha_u, alpha_v) / (4.0 * xp.sqrt(xp.maximum(cos_i * cos_o, 1e-12)))
