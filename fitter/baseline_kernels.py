"""Compiled kernels of :mod:`fitter.baselines` and :mod:`fitter.ggx_baseline`: the
anisotropic GGX lobe of our model and the closed-form colours (a_d, k_s) of a lobe, per
sample and per texel (numba, compiled once and cached on disk).

The baselines' fit evaluates a lobe for hundreds of candidate parameters and every
Levenberg–Marquardt step; in numpy each of the formula's steps (half vector, rotation,
D, Λ, Fresnel) is a pass over (Q, N) arrays. Here each sample is one pass of scalar
arithmetic, the same formulas as :func:`microfacet.analytic.ggx`,
:func:`microfacet.analytic.ggx_lambda` and :func:`microfacet.ops.fresnel_normalised`.
"""
from __future__ import annotations

import math

import numpy as np

from microfacet.ops import ETA_FLOOR

from .jit import kernel



@kernel(inline="always")
def _smith_sigma(kx, ky, kz, c, s, au, av):
    """σ(k) = (k·n)(1 + Λ(k)) for Smith GGX with axes turned by the angle of (c, s)."""
    x, y = c * kx + s * ky, -s * kx + c * ky          # rotate_z(k, −angle)
    cz = min(max(kz, 1e-12), 1.0)
    a2_tan2 = (x * x * au * au + y * y * av * av) / (cz * cz)
    return max(kz, 1e-9) * (1.0 + 0.5 * (-1.0 + math.sqrt(1.0 + a2_tan2)))


@kernel(inline="always")
def _fresnel_normalised(cos_theta, eta):
    """F(cos θ; η) / F(1; η) (microfacet.ops.fresnel_normalised)."""
    eta = max(eta, ETA_FLOOR)
    f0 = (eta - 1.0) / (eta + 1.0)
    c = min(max(cos_theta, 0.0), 1.0)
    g = math.sqrt(max(eta * eta - 1.0 + c * c, 0.0))
    a = (g - c) / (g + c)
    b = (c * (g + c) - 1.0) / (c * (g - c) + 1.0)
    return 0.5 * a * a * (1.0 + b * b) / (f0 * f0)


@kernel
def fresnel_at_samples(cos_d, eta):
    """F̂(cos θ_d; η) (Q, N) at per-sample ``cos_d`` (Q, N) and per-texel ``eta`` (N,):
    :func:`microfacet.ops.fresnel_normalised` in one pass, the same values to the bit."""
    q, n = cos_d.shape
    out = np.empty((q, n))
    for j in range(q):
        for t in range(n):
            out[j, t] = _fresnel_normalised(cos_d[j, t], eta[t])
    return out


@kernel(inline="always")
def _ggx_d(hx, hy, hz, c, s, au, av):
    """Anisotropic GGX D(h) with axes turned by the angle of (c, s)."""
    if hz <= 0.0:
        return 0.0
    x, y = c * hx + s * hy, -s * hx + c * hy          # rotate_z(h, −angle)
    cz = max(hz, 1e-9)
    sx, sy = -x / cz, -y / cz
    r2 = (sx / au) ** 2 + (sy / av) ** 2
    return 1.0 / (math.pi * au * av * (1.0 + r2) ** 2) / cz ** 4


@kernel
def ggx_lobe(wi, wo, alpha_u, alpha_v, angle, eta):
    """F̂ D_GGX / (4 σ(i) σ(o)) (Q, N) for directions ``wi`` (Q, N, 3) and ``wo`` (Q, N, 3)
    (broadcast views allowed) and per-texel parameters (N,); 0 below the horizon."""
    q, n = wi.shape[0], wi.shape[1]
    out = np.empty((q, n))
    cos, sin = np.cos(angle), np.sin(angle)
    for j in range(q):
        for t in range(n):
            ix, iy, iz = wi[j, t, 0], wi[j, t, 1], wi[j, t, 2]
            ox, oy, oz = wo[j, t, 0], wo[j, t, 1], wo[j, t, 2]
            if not (iz > 0.0 and oz > 0.0):
                out[j, t] = 0.0
                continue
            au, av, c, s = alpha_u[t], alpha_v[t], cos[t], sin[t]
            hx, hy, hz = ix + ox, iy + oy, iz + oz
            norm = max(math.sqrt(hx * hx + hy * hy + hz * hz), 1e-12)
            hx, hy, hz = hx / norm, hy / norm, hz / norm
            d = _ggx_d(hx, hy, hz, c, s, au, av)
            fr = _fresnel_normalised(ix * hx + iy * hy + iz * hz, eta[t])
            out[j, t] = fr * d / (4.0 * _smith_sigma(ix, iy, iz, c, s, au, av)
                                  * _smith_sigma(ox, oy, oz, c, s, au, av))
    return out


@kernel
def take_rows(a, idx):
    """``a`` (Q, N, C) at the rows ``idx`` (K, N) of each column: (K, N, C), as
    ``numpy.take_along_axis(a, idx[..., None], 0)`` (without its (K, N, C) index arrays)."""
    k, n = idx.shape
    out = np.empty((k, n, a.shape[2]))
    for i in range(k):
        for t in range(n):
            out[i, t] = a[idx[i, t], t]
    return out


@kernel
def solve_colours(g, rho, w2, residuals):
    """Per texel and channel, min Σ_q w² (d + k g − ρ)² over d ∈ [0, 1/π], k ≥ 0
    (:func:`fitter.baselines._solve_colours`). Returns a_d = π d (N, 3), k_s (N, 3), the
    weighted RSS (N,) and, with ``residuals``, w (d + k g − ρ) (N, Q, 3) (else empty)."""
    q, n = g.shape
    s11, s1g, sgg = np.zeros(n), np.zeros(n), np.zeros(n)
    s1r, sgr = np.zeros((n, 3)), np.zeros((n, 3))
    for j in range(q):                      # sample-major: the arrays' own order
        for t in range(n):
            w, gj = w2[j, t], g[j, t]
            s11[t] += w
            s1g[t] += w * gj
            sgg[t] += w * gj * gj
            for ch in range(3):
                s1r[t, ch] += w * rho[j, t, ch]
                sgr[t, ch] += w * gj * rho[j, t, ch]
    d, k = np.empty((n, 3)), np.empty((n, 3))
    for t in range(n):
        _colours(s11[t], s1g[t], sgg[t], s1r[t], sgr[t], d[t], k[t])
    rss = np.zeros(n)
    res = np.empty((n, q if residuals else 0, 3))
    for j in range(q):
        for t in range(n):
            for ch in range(3):
                r = d[t, ch] + k[t, ch] * g[j, t] - rho[j, t, ch]
                rss[t] += w2[j, t] * r * r
                if residuals:
                    res[t, j, ch] = math.sqrt(w2[j, t]) * r
    return math.pi * d, k, rss, res


# -- the GGX baseline's fit, one texel at a time ------------------------------------------------
# A texel's samples are held as columns (one array per quantity, Q long) of what no lobe
# parameter changes: the lobe's frame turns h, i and o, and the rest is precomputed, so that
# the loop over the samples is branch-free and vectorises. With
#   D = 1 / (π α_u α_v (1 + r²)² cos⁴θ_h),   r² = (x²/α_u² + y²/α_v²) / cos²θ_h,
#   σ(k) = (k·n) (1 + Λ(k)),   2 (1 + Λ) = 1 + √(1 + (x² α_u² + y² α_v²) / cos²θ_k),
# the lobe is g = F̂ D / (4 σ(i) σ(o)) = [F̂ / (4 cos⁴θ_h (i·n)(o·n))] · 4 / (π α_u α_v (1 + r²)² 2(1+Λ_i) 2(1+Λ_o)).
_H_X, _H_Y, _H_IC2, _I_X, _I_Y, _I_IC2, _O_X, _O_Y, _O_IC2, _SCALE, _COS_D, _W2 = range(12)


@kernel
def _texel_columns(wi, wo, rho, w2, t):
    """Texel ``t``'s samples as columns (12, Q) (the rows _H_X ... _W2; _SCALE without F̂,
    0 below the horizon) and ρ (3, Q)."""
    q = wi.shape[0]
    col, rho_t = np.empty((12, q)), np.empty((3, q))
    for j in range(q):
        ix, iy, iz = wi[j, t, 0], wi[j, t, 1], wi[j, t, 2]
        ox, oy, oz = wo[j, t, 0], wo[j, t, 1], wo[j, t, 2]
        hx, hy, hz = ix + ox, iy + oy, iz + oz
        norm = max(math.sqrt(hx * hx + hy * hy + hz * hz), 1e-12)
        hx, hy, hz = hx / norm, hy / norm, hz / norm
        czh = max(hz, 1e-9)
        up = 1.0 if (iz > 0.0 and oz > 0.0) else 0.0
        col[_H_X, j], col[_H_Y, j], col[_H_IC2, j] = hx, hy, 1.0 / (czh * czh)
        col[_I_X, j], col[_I_Y, j], col[_I_IC2, j] = ix, iy, 1.0 / min(max(iz, 1e-12), 1.0) ** 2
        col[_O_X, j], col[_O_Y, j], col[_O_IC2, j] = ox, oy, 1.0 / min(max(oz, 1e-12), 1.0) ** 2
        col[_SCALE, j] = up / (4.0 * czh ** 4 * max(iz, 1e-9) * max(oz, 1e-9))
        col[_COS_D, j] = ix * hx + iy * hy + iz * hz
        col[_W2, j] = w2[j, t]
        for ch in range(3):
            rho_t[ch, j] = rho[j, t, ch]
    return col, rho_t


@kernel
def _with_fresnel(col, eta, scale):
    """``scale`` (Q,) = F̂(i·h; η) × the column _SCALE."""
    for j in range(col.shape[1]):
        scale[j] = _fresnel_normalised(col[_COS_D, j], eta) * col[_SCALE, j]


@kernel
def _lobe_columns(col, scale, au, av, angle, g):
    """The lobe g (Q,) of one texel's columns for α_u, α_v, ψ (F̂ in ``scale``)."""
    c, s = math.cos(angle), math.sin(angle)
    iau2, iav2, au2, av2 = 1.0 / (au * au), 1.0 / (av * av), au * au, av * av
    k = 4.0 / (math.pi * au * av)
    for j in range(col.shape[1]):
        x, y = c * col[_H_X, j] + s * col[_H_Y, j], c * col[_H_Y, j] - s * col[_H_X, j]
        r2 = 1.0 + (x * x * iau2 + y * y * iav2) * col[_H_IC2, j]
        x, y = c * col[_I_X, j] + s * col[_I_Y, j], c * col[_I_Y, j] - s * col[_I_X, j]
        li = 1.0 + math.sqrt(1.0 + (x * x * au2 + y * y * av2) * col[_I_IC2, j])
        x, y = c * col[_O_X, j] + s * col[_O_Y, j], c * col[_O_Y, j] - s * col[_O_X, j]
        lo = 1.0 + math.sqrt(1.0 + (x * x * au2 + y * y * av2) * col[_O_IC2, j])
        g[j] = scale[j] * k / (r2 * r2 * li * lo)


@kernel
def _colours(s11, s1g, sgg, s1r, sgr, d, k):
    """The 2 × 2 non-negative least squares of :func:`solve_colours` from its sums:
    d = a_d/π and k (3,) into ``d``, ``k``."""
    det = s11 * sgg - s1g * s1g
    ok = det > 1e-12 * max(s11 * sgg, 1e-300)
    for ch in range(3):
        if ok:
            dc = (sgg * s1r[ch] - s1g * sgr[ch]) / det
            kc = (s11 * sgr[ch] - s1g * s1r[ch]) / det
        else:
            dc, kc = s1r[ch] / max(s11, 1e-300), 0.0
        if kc < 0.0:          # active set: a negative lobe means diffuse only
            dc = s1r[ch] / max(s11, 1e-300)
        d[ch] = min(max(dc, 0.0), 1.0 / math.pi)
        k[ch] = max((sgr[ch] - d[ch] * s1g) / max(sgg, 1e-300), 0.0) if sgg > 0.0 else 0.0


@kernel
def _lobe_sums(g, w2, rho_t, sgr):
    """Σ w² g, Σ w² g² and Σ w² g ρ (into ``sgr``) over one texel's samples."""
    s1g = sgg = 0.0
    sgr[:] = 0.0
    for j in range(g.shape[0]):
        wg = w2[j] * g[j]
        s1g += wg
        sgg += wg * g[j]
        for ch in range(3):
            sgr[ch] += wg * rho_t[ch, j]
    return s1g, sgg


@kernel
def ggx_grid_search(wi, wo, rho, w2, alpha_u, alpha_v, angle, eta):
    """Per texel, the first of the C candidates (decoded parameters (C,) each) with the
    smallest RSS after the colour fit: (N,) candidate indices. The RSS is expanded in
    the sums (Σ w² (d + k g − ρ)² = d² Σw² + k² Σw²g² + Σw²ρ² + 2dk Σw²g − 2d Σw²ρ − 2k Σw²gρ),
    so each candidate is one pass over the samples."""
    n, q = wi.shape[1], wi.shape[0]
    best = np.zeros(n, np.int64)
    g, scale = np.empty(q), np.empty(q)
    s1r, srr, sgr, d, k = np.empty(3), np.empty(3), np.empty(3), np.empty(3), np.empty(3)
    for t in range(n):
        col, rho_t = _texel_columns(wi, wo, rho, w2, t)
        w2_t = col[_W2]
        s11 = w2_t.sum()
        for ch in range(3):
            s1r[ch], srr[ch] = (w2_t * rho_t[ch]).sum(), (w2_t * rho_t[ch] ** 2).sum()
        best_rss, scale_eta = np.inf, np.nan
        for c in range(alpha_u.shape[0]):
            if eta[c] != scale_eta:
                _with_fresnel(col, eta[c], scale)
                scale_eta = eta[c]
            _lobe_columns(col, scale, alpha_u[c], alpha_v[c], angle[c], g)
            s1g, sgg = _lobe_sums(g, w2_t, rho_t, sgr)
            _colours(s11, s1g, sgg, s1r, sgr, d, k)
            rss = 0.0
            for ch in range(3):
                rss += (d[ch] * d[ch] * s11 + k[ch] * k[ch] * sgg + srr[ch] + 2.0 * d[ch] * k[ch] * s1g
                        - 2.0 * d[ch] * s1r[ch] - 2.0 * k[ch] * sgr[ch])
            if rss < best_rss:
                best_rss, best[t] = rss, c
    return best


@kernel
def _fixed_sums(col, rho_t):
    """What no lobe parameter changes in :func:`_ggx_residuals`: Σ w², Σ w² ρ (3,) and the
    weights w (Q,) of one texel's columns (made once per texel, not per evaluation)."""
    w2 = col[_W2]
    s1r = np.empty(3)
    for ch in range(3):
        s1r[ch] = (w2 * rho_t[ch]).sum()
    return w2.sum(), s1r, np.sqrt(w2)


@kernel
def _ggx_residuals(theta, lo, hi, col, rho_t, fixed, g, scale, r):
    """Residuals w (a_d/π + k_s g − ρ) (Q × 3,) into ``r`` for θ = (log α_u, log α_v, ψ,
    log(η − 1)), clipped to [lo, hi] and ψ taken mod π (AnisotropicGGX._decode); the RSS.
    ``fixed``: the texel's :func:`_fixed_sums`."""
    _with_fresnel(col, 1.0 + math.exp(min(max(theta[3], lo[3]), hi[3])), scale)
    _lobe_columns(col, scale, math.exp(min(max(theta[0], lo[0]), hi[0])),
                  math.exp(min(max(theta[1], lo[1]), hi[1])), theta[2] % math.pi, g)
    s11, s1r, w = fixed
    w2 = col[_W2]
    sgr, d, k = np.empty(3), np.empty(3), np.empty(3)
    s1g, sgg = _lobe_sums(g, w2, rho_t, sgr)
    _colours(s11, s1g, sgg, s1r, sgr, d, k)
    rss = 0.0
    q = g.shape[0]
    for ch in range(3):
        for j in range(q):
            e = d[ch] + k[ch] * g[j] - rho_t[ch, j]
            rss += w2[j] * e * e
            r[ch * q + j] = w[j] * e
    return rss


@kernel
def _normal_equations(jac, r):
    """JᵀJ and Jᵀr of a Jacobian ``jac`` (4, M) of the four parameters θ by plain loops:
    BLAS would sum in an order that depends on its thread count, and a chunk's fit must
    not depend on where it runs. Each of the 14 sums runs over the samples in order;
    they run side by side in registers (one after another, each waited on its own
    additions: 5 times as long)."""
    m = jac.shape[1]
    s00 = s01 = s02 = s03 = s11 = s12 = s13 = s22 = s23 = s33 = 0.0
    r0 = r1 = r2 = r3 = 0.0
    j0, j1, j2, j3 = jac[0], jac[1], jac[2], jac[3]
    for k in range(m):
        a, b, c, d, e = j0[k], j1[k], j2[k], j3[k], r[k]
        r0 += a * e
        r1 += b * e
        r2 += c * e
        r3 += d * e
        s00 += a * a
        s01 += a * b
        s02 += a * c
        s03 += a * d
        s11 += b * b
        s12 += b * c
        s13 += b * d
        s22 += c * c
        s23 += c * d
        s33 += d * d
    jtj = np.array([[s00, s01, s02, s03], [s01, s11, s12, s13], [s02, s12, s22, s23], [s03, s13, s23, s33]])
    return jtj, np.array([r0, r1, r2, r3])


@kernel
def ggx_levenberg_marquardt(wi, wo, rho, w2, theta0, lo, hi, max_iter, tol):
    """Levenberg–Marquardt on the variable-projected residuals of each texel from
    ``theta0`` (N, 4), as :meth:`fitter.baselines.AnalyticBaseline._levenberg_marquardt`
    does it batched: forward-difference Jacobians, λ ÷ 3 on success and × 4 on failure,
    done at a relative RSS decrease below ``tol`` or λ ≥ 10⁶; steps clipped to the
    texel's [lo, hi] ((N, 4) each; lo = hi holds a parameter)."""
    n, q = wi.shape[1], wi.shape[0]
    p, m, eps = theta0.shape[1], 3 * q, 1e-4
    out = theta0.copy()
    g, scale = np.empty(q), np.empty(q)
    r, r_new, jac, th = np.empty(m), np.empty(m), np.empty((p, m)), np.empty(p)
    for t in range(n):
        col, rho_t = _texel_columns(wi, wo, rho, w2, t)
        fixed = _fixed_sums(col, rho_t)
        theta = out[t].copy()
        lo_t, hi_t = lo[t], hi[t]
        lam = 1e-2
        rss = _ggx_residuals(theta, lo_t, hi_t, col, rho_t, fixed, g, scale, r)
        for _ in range(max_iter):
            for j in range(p):
                th[:] = theta
                th[j] += eps
                _ggx_residuals(th, lo_t, hi_t, col, rho_t, fixed, g, scale, r_new)
                for i in range(m):
                    jac[j, i] = (r_new[i] - r[i]) / eps
            a, jtr = _normal_equations(jac, r)
            for i in range(p):
                a[i, i] += lam * (a[i, i] + 1e-9)
            trial = theta - np.linalg.solve(a, jtr)
            for i in range(p):
                trial[i] = min(max(trial[i], lo_t[i]), hi_t[i])
            rss_new = _ggx_residuals(trial, lo_t, hi_t, col, rho_t, fixed, g, scale, r_new)
            old = rss
            better = rss_new < old
            if better:
                theta, rss = trial, rss_new
                r[:] = r_new
            lam = min(max(lam / 3.0 if better else lam * 4.0, 1e-7), 1e7)
            if (better and old - rss_new <= tol * max(old, 1e-300)) or lam >= 1e6:
                break
        out[t] = theta
    return out
