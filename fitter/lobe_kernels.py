"""Compiled kernels of the shape prior (:mod:`fitter.prior`) and of the partial fit's
table (:mod:`fitter.partial`): the lobes evaluated at the samples and at the bins, the
normal equations of one lobe and the stopping test's change
(numba, compiled once and cached on disk).

Each is one pass over its (Q, N) or (N, bins) arrays instead of numpy's pass per
operation; the arithmetic is that of the numpy forms they replace.
"""
from __future__ import annotations

import math

import numba
import numpy as np


@numba.njit(cache=True, nogil=True, inline="always")
def _lobes_at(f, beta, t):
    """Σ_k 1 / max(X·β_k, 1e-9)² of texel ``t``'s lobes β (N, K, 6) at features ``f`` (6,)."""
    e = 0.0
    for k in range(beta.shape[1]):
        y = max(f[0] * beta[t, k, 0] + f[1] * beta[t, k, 1] + f[2] * beta[t, k, 2]
                + f[3] * beta[t, k, 3] + f[4] * beta[t, k, 4] + f[5] * beta[t, k, 5], 1e-9)
        e += 1.0 / (y * y)
    return e


@numba.njit(cache=True, nogil=True)
def lobes_at_samples(beta, feats, cos4):
    """E (Q, N) of the lobes β (N, K, 6) at per-texel features (Q, N, 6), cos⁴θ (Q, N)."""
    q, n = cos4.shape
    out = np.empty((q, n))
    for j in range(q):
        for t in range(n):
            out[j, t] = _lobes_at(feats[j, t], beta, t) / cos4[j, t]
    return out


@numba.njit(cache=True, nogil=True)
def lobes_at_directions(beta, feats, cos4):
    """E (N, M) of every texel's lobes β (N, K, 6) at M common directions (features
    (M, 6), cos⁴θ (M,))."""
    n, nb = beta.shape[0], cos4.shape[0]
    out = np.empty((n, nb))
    for t in range(n):
        for b in range(nb):
            out[t, b] = _lobes_at(feats[b], beta, t) / cos4[b]
    return out


@numba.njit(cache=True, nogil=True)
def lobes_times_ratio(beta, feats, cos4, ratio, region):
    """max(E · r, 0) (N, M): :func:`lobes_at_directions` times r = ``ratio`` (N, M) where
    ``region`` (N, M) and ratio > 0, else 1."""
    n, nb = beta.shape[0], cos4.shape[0]
    out = np.empty((n, nb))
    for t in range(n):
        for b in range(nb):
            e = _lobes_at(feats[b], beta, t) / cos4[b]
            r = ratio[t, b]
            out[t, b] = max(e * r if (region[t, b] and r > 0.0) else e, 0.0)
    return out


@numba.njit(cache=True, nogil=True)
def lobe_normal_equations(e, weight, feats_t, cos4, power):
    """The weighted least squares of one lobe (:func:`fitter.prior.fit_lobe`), per texel:
    y = (E cos⁴)^(−½) and W = weight · E cos⁴ · (E / E_max)^power over E > 0, features
    ``feats_t`` (N, Q, 6). Returns Xᵀ W X (N, 6, 6), Xᵀ W y (N, 6), Σ W (N,) and the
    smallest y of positive weight (N,; inf where none)."""
    q, n = e.shape
    m, b = np.zeros((n, 6, 6)), np.zeros((n, 6))
    wsum, y_min = np.zeros(n), np.full(n, np.inf)
    for t in range(n):
        emax = 0.0
        for j in range(q):
            if e[j, t] > 0.0:
                emax = max(emax, e[j, t])
        for j in range(q):
            ej = e[j, t]
            if not ej > 0.0:
                continue
            ec = ej * cos4[j, t]
            rel = ej / max(emax, 1e-300)
            w = weight[j, t] * ec * (rel if power == 1.0 else rel ** power)
            if w == 0.0:
                continue
            y = 1.0 / math.sqrt(ec)
            wsum[t] += w
            if w > 0.0:
                y_min[t] = min(y_min[t], y)
            f = feats_t[t, j]
            for r in range(6):
                wf = w * f[r]
                b[t, r] += wf * y
                for c in range(r, 6):
                    m[t, r, c] += wf * f[c]
        for r in range(6):
            for c in range(r):
                m[t, r, c] = m[t, c, r]
    return m, b, wsum, y_min


@numba.njit(cache=True, nogil=True)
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
