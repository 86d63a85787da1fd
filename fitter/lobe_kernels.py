"""Compiled kernels of the shape prior (:mod:`fitter.prior`) and of the partial fit's
table (:mod:`fitter.partial`): the lobes evaluated at the samples and at the bins, the
normal equations of one lobe, the lobes' misfits and the stopping test's change
(numba, compiled once and cached on disk).

Each is one pass over its arrays instead of numpy's pass per operation; the arithmetic,
and the order of every sum, is that of the numpy forms they replace, so the results are
the same to the bit. The per-sample kernels take *texel-major* (N, Q) arrays: a texel's
samples lie side by side. Walking one texel's samples down a (Q, N) array instead jumps
N × 8 bytes per sample, and at a power-of-two N (the default chunks) every such jump
lands in the same cache set: reading them so took 5 to 25 times as long (docs/benchmarks.md,
"The prior fits texel-major").
:func:`fitter.splat_kernels.transposed` turns one layout into the other.
"""
from __future__ import annotations

import math

import numpy as np

from .jit import kernel



@kernel(inline="always")
def _features(sx, sy, f):
    """The slope features [1, s_x, s_y, s_x², s_y², s_x s_y] of one sample into ``f`` (6,)
    (:func:`fitter.prior.slope_features`)."""
    f[0], f[1], f[2], f[3], f[4], f[5] = 1.0, sx, sy, sx * sx, sy * sy, sx * sy


@kernel(inline="always")
def _lobes_at(sx, sy, beta, t):
    """Σ_k 1 / max(X·β_k, 1e-9)² of texel ``t``'s lobes β (N, K, 6) at the slope (s_x, s_y)."""
    e = 0.0
    for k in range(beta.shape[1]):
        y = max(1.0 * beta[t, k, 0] + sx * beta[t, k, 1] + sy * beta[t, k, 2]
                + (sx * sx) * beta[t, k, 3] + (sy * sy) * beta[t, k, 4] + (sx * sy) * beta[t, k, 5], 1e-9)
        e += 1.0 / (y * y)
    return e


@kernel
def lobes_at_samples(beta, slopes_t, cos4_t):
    """E (N, Q) of the lobes β (N, K, 6) at per-texel slopes (N, Q, 2), cos⁴θ (N, Q)."""
    n, q = cos4_t.shape
    out = np.empty((n, q))
    for t in range(n):
        for j in range(q):
            out[t, j] = _lobes_at(slopes_t[t, j, 0], slopes_t[t, j, 1], beta, t) / cos4_t[t, j]
    return out


@kernel
def _lobes_row(beta, t, fm, cos4, out):
    """:func:`_lobes_at` / cos⁴θ of texel ``t``'s lobes at M common directions into
    ``out`` (M,), from features held feature-major, ``fm`` (6, M): lobe by lobe, each a
    loop over the directions that vectorises (the sums over the lobes run in the same
    order as :func:`_lobes_at`'s, so the values are the same to the bit)."""
    out[:] = 0.0
    for k in range(beta.shape[1]):
        b0, b1, b2, b3, b4, b5 = beta[t, k, 0], beta[t, k, 1], beta[t, k, 2], beta[t, k, 3], beta[t, k, 4], beta[t, k, 5]
        for b in range(out.shape[0]):
            y = max(fm[0, b] * b0 + fm[1, b] * b1 + fm[2, b] * b2 + fm[3, b] * b3 + fm[4, b] * b4 + fm[5, b] * b5,
                    1e-9)
            out[b] += 1.0 / (y * y)
    for b in range(out.shape[0]):
        out[b] = out[b] / cos4[b]


@kernel
def lobes_at_directions(beta, fm, cos4):
    """E (N, M) of every texel's lobes β (N, K, 6) at M common directions (features
    feature-major (6, M), cos⁴θ (M,))."""
    out = np.empty((beta.shape[0], cos4.shape[0]))
    for t in range(beta.shape[0]):
        _lobes_row(beta, t, fm, cos4, out[t])
    return out


@kernel
def lobes_times_ratio(beta, fm, cos4, ratio, region):
    """max(E · r, 0) (N, M): :func:`lobes_at_directions` times r = ``ratio`` (N, M) where
    ``region`` (N, M) and ratio > 0, else 1."""
    out = np.empty((beta.shape[0], cos4.shape[0]))
    for t in range(beta.shape[0]):
        row = out[t]
        _lobes_row(beta, t, fm, cos4, row)
        for b in range(row.shape[0]):
            r = ratio[t, b]
            row[b] = max(row[b] * r if (region[t, b] and r > 0.0) else row[b], 0.0)
    return out


@kernel(inline="always")
def _positive_max(e):
    """E_max: the largest positive entry of one texel's ``e`` (Q,), 0 where none is."""
    emax = 0.0
    for j in range(e.shape[0]):
        if e[j] > 0.0:
            emax = max(emax, e[j])
    return emax


@kernel
def lobe_normal_equations(e_t, weight_t, slopes_t, cos4_t, power):
    """The weighted least squares of one lobe (:func:`fitter.prior.fit_lobe`), per texel:
    y = (E cos⁴)^(−½) and W = weight · E cos⁴ · (E / E_max)^power over E > 0; all (N, Q),
    slopes (N, Q, 2), whose features X (:func:`_features`) are made here: read from
    memory, the (N, Q, 6) features of a chunk made each call memory-bound. Returns
    Xᵀ W X (N, 6, 6), Xᵀ W y (N, 6), Σ W (N,) and the smallest y of positive weight
    (N,; inf where none)."""
    n, q = e_t.shape
    m, b = np.zeros((n, 6, 6)), np.zeros((n, 6))
    wsum, y_min = np.zeros(n), np.full(n, np.inf)
    f = np.empty(6)
    for t in range(n):
        e = e_t[t]
        emax = _positive_max(e)
        for j in range(q):
            ej = e[j]
            if not ej > 0.0:
                continue
            ec = ej * cos4_t[t, j]
            rel = ej / max(emax, 1e-300)
            w = weight_t[t, j] * ec * (rel if power == 1.0 else rel ** power)
            if w == 0.0:
                continue
            y = 1.0 / math.sqrt(ec)
            wsum[t] += w
            if w > 0.0:
                y_min[t] = min(y_min[t], y)
            _features(slopes_t[t, j, 0], slopes_t[t, j, 1], f)
            for r in range(6):
                wf = w * f[r]
                b[t, r] += wf * y
                for c in range(r, 6):
                    m[t, r, c] += wf * f[c]
        for r in range(6):
            for c in range(r):
                m[t, r, c] = m[t, c, r]
    return m, b, wsum, y_min


@kernel(inline="always")
def _weight_residual(e, e_fit, weight, emax, power):
    """W = weight (E/E_max)^power and r = Ê/E − 1 of one sample, (0, 0) where E ≤ 0."""
    if not e > 0.0:
        return 0.0, 0.0
    rel = e / max(emax, 1e-300)
    return weight * (rel if power == 1.0 else rel ** power), e_fit / e - 1.0


@kernel
def lobe_misfits(e_t, fit_t, weight_t, power):
    """Per texel (N, Q arrays): the misfit Σ W r² / Σ W and its noise part
    ½ Σ W' (r_j − r_{j−1})² / Σ W', W' = √(W_j W_{j−1}), over consecutive samples
    (:func:`fitter.prior.lobe_misfit`, :func:`fitter.prior.noise_misfit`)."""
    n, q = e_t.shape
    misfit, noise = np.empty(n), np.empty(n)
    for t in range(n):
        e = e_t[t]
        emax = _positive_max(e)
        s_wrr = s_w = s_pdd = s_p = 0.0
        w_prev = r_prev = 0.0
        for j in range(q):
            w, r = _weight_residual(e[j], fit_t[t, j], weight_t[t, j], emax, power)
            s_wrr += w * r * r
            s_w += w
            if j > 0:
                wp = math.sqrt(w * w_prev)
                d = r - r_prev
                s_pdd += wp * (d * d)
                s_p += wp
            w_prev, r_prev = w, r
        misfit[t] = s_wrr / max(s_w, 1e-300)
        noise[t] = 0.5 * s_pdd / max(s_p, 1e-300)
    return misfit, noise


@kernel
def relative_change(tables, previous):
    """Mean over texels of ‖D − D_previous‖ / max(‖D_previous‖, 1e-30)."""
    n, total = tables.shape[0], 0.0
    for t in range(n):
        num = den = 0.0
        for b in range(tables.shape[1]):
            d = tables[t, b] - previous[t, b]
            num += d * d
            den += previous[t, b] * previous[t, b]
        total += math.sqrt(num) / max(math.sqrt(den), 1e-30)
    return total / n
