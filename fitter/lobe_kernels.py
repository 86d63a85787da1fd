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
    slopes (N, Q, 2), whose features X (:func:`fitter.prior.slope_features`) are made
    here. Returns Xᵀ W X (N, 6, 6), Xᵀ W y (N, 6), Σ W (N,) and the smallest y of
    positive weight (N,; inf where none). The 27 sums run over the samples in order, in
    registers (:func:`_accumulate_lobe`): summed into arrays, each waited on its own store."""
    n, q = e_t.shape
    m, b = np.zeros((n, 6, 6)), np.zeros((n, 6))
    wsum, y_min = np.zeros(n), np.full(n, np.inf)
    for t in range(n):
        sums = _accumulate_lobe(e_t[t], weight_t[t], slopes_t[t], cos4_t[t], power)
        k = 0
        for r in range(6):
            for c in range(r, 6):
                m[t, r, c] = m[t, c, r] = sums[k]
                k += 1
        for r in range(6):
            b[t, r] = sums[21 + r]
        wsum[t], y_min[t] = sums[27], sums[28]
    return m, b, wsum, y_min


@kernel(inline="always")
def _accumulate_lobe(e, weight, slopes, cos4, power):
    """One texel's sums of :func:`lobe_normal_equations`: the upper triangle of Xᵀ W X
    row by row (21), Xᵀ W y (6), Σ W and the smallest y, as one tuple."""
    emax = _positive_max(e)
    ws, ym = 0.0, np.inf
    m00 = m01 = m02 = m03 = m04 = m05 = m11 = m12 = m13 = m14 = m15 = 0.0
    m22 = m23 = m24 = m25 = m33 = m34 = m35 = m44 = m45 = m55 = 0.0
    b0 = b1 = b2 = b3 = b4 = b5 = 0.0
    for j in range(e.shape[0]):
        ej = e[j]
        if not ej > 0.0:
            continue
        ec = ej * cos4[j]
        rel = ej / max(emax, 1e-300)
        w = weight[j] * ec * (rel if power == 1.0 else rel ** power)
        if w == 0.0:
            continue
        y = 1.0 / math.sqrt(ec)
        ws += w
        if w > 0.0:
            ym = min(ym, y)
        f1, f2 = slopes[j, 0], slopes[j, 1]
        f3, f4, f5 = f1 * f1, f2 * f2, f1 * f2          # the features [1, s_x, s_y, s_x², s_y², s_x s_y]
        w0, w1, w2, w3, w4, w5 = w * 1.0, w * f1, w * f2, w * f3, w * f4, w * f5
        b0 += w0 * y
        b1 += w1 * y
        b2 += w2 * y
        b3 += w3 * y
        b4 += w4 * y
        b5 += w5 * y
        m00 += w0 * 1.0
        m01 += w0 * f1
        m02 += w0 * f2
        m03 += w0 * f3
        m04 += w0 * f4
        m05 += w0 * f5
        m11 += w1 * f1
        m12 += w1 * f2
        m13 += w1 * f3
        m14 += w1 * f4
        m15 += w1 * f5
        m22 += w2 * f2
        m23 += w2 * f3
        m24 += w2 * f4
        m25 += w2 * f5
        m33 += w3 * f3
        m34 += w3 * f4
        m35 += w3 * f5
        m44 += w4 * f4
        m45 += w4 * f5
        m55 += w5 * f5
    return (m00, m01, m02, m03, m04, m05, m11, m12, m13, m14, m15, m22, m23, m24, m25, m33, m34, m35, m44,
            m45, m55, b0, b1, b2, b3, b4, b5, ws, ym)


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


@kernel
def _block_sum(a, lo, n):
    """Σ a[lo:lo + n], n ≤ 128, as numpy sums a block: eight partial sums (n ≥ 8)."""
    if n < 8:
        res = 0.0
        for i in range(n):
            res += a[lo + i]
        return res
    r = a[lo:lo + 8].copy()
    i = 8
    while i < n - n % 8:
        for k in range(8):
            r[k] += a[lo + i + k]
        i += 8
    res = ((r[0] + r[1]) + (r[2] + r[3])) + ((r[4] + r[5]) + (r[6] + r[7]))
    for k in range(i, n):
        res += a[lo + k]
    return res


@kernel
def _pairwise_sum(a, n):
    """Σ a[:n] in numpy's pairwise order (blocks of at most 128, halves above: the left
    half n/2 rounded down to a multiple of 8), so that a row's sum is ``numpy.sum``'s.
    The halving is walked with an explicit stack: numba's disk cache does not keep a
    recursive function safely."""
    lo_s, n_s, left_s = np.empty(64, np.int64), np.empty(64, np.int64), np.empty(64)
    stage = np.zeros(64, np.int64)           # 0: split, 1: left half done, 2: both done
    lo_s[0], n_s[0], top, value = 0, n, 0, 0.0
    while top >= 0:
        lo, m = lo_s[top], n_s[top]
        if m <= 128:
            value = _block_sum(a, lo, m)
            top -= 1
        else:
            half = m // 2 - (m // 2) % 8
            if stage[top] == 0:
                stage[top] = 1
                top += 1
                lo_s[top], n_s[top], stage[top] = lo, half, 0
                continue
            if stage[top] == 1:
                left_s[top], stage[top] = value, 2
                top += 1
                lo_s[top], n_s[top], stage[top] = lo + half, m - half, 0
                continue
            value = left_s[top] + value
            top -= 1
    return value


@kernel
def completed_tables(tables, base, region):
    """:meth:`fitter.partial.PartialNDFFit._completed` per texel (N, M arrays): ``tables``
    in ``region``, elsewhere ``base`` scaled by s = Σ_region tables·base / Σ_region base²
    (sums in numpy's order: the values are its form's)."""
    n, m = tables.shape
    out = np.empty((n, m))
    tb, bb = np.empty(m), np.empty(m)
    for t in range(n):
        for b in range(m):
            inside = region[t, b]
            tb[b] = tables[t, b] * base[t, b] if inside else 0.0
            bb[b] = base[t, b] * base[t, b] if inside else 0.0
        scale = (0.0 + _pairwise_sum(tb, m)) / max(0.0 + _pairwise_sum(bb, m), 1e-300)
        for b in range(m):
            out[t, b] = tables[t, b] if region[t, b] else scale * base[t, b]
    return out
