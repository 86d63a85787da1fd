"""Compiled kernels of the NDFs' rotation about n (docs/method.md §6): the dictionary's
turn of every texel's table to its atom and back (:mod:`fitter.dictionary`), and the
sums of the sub-bin rotation search (:func:`fitter.synthesis_match.refine_rotation`).

numpy gathered each turned table with ``take_along_axis`` ((T, nt, nφ) index arrays) and
formed every product of the search as its own (P, nt, nφ) temporary; these read each
table once. Settings in :mod:`fitter.jit`.
"""
from __future__ import annotations

import math

import numpy as np

from .jit import kernel


@kernel
def rotate_rows(tables, angle):
    """:meth:`microfacet.grid.NDFGrid.rotate` of T tables (T, nt, nφ) by T angles (radians),
    the same arithmetic in float64: the turn by whole bins, then the linear interpolation
    towards the next bin, (1 − f) D[j − s] + f D[j − s − 1]. Returns (T, nt, nφ) float64."""
    t_n, nt, nphi = tables.shape
    out = np.empty((t_n, nt, nphi))
    step = 2.0 * math.pi / nphi
    for t in range(t_n):
        shift = angle[t] / step
        whole = math.floor(shift)
        frac = shift - whole
        s = int(whole) % nphi
        for i in range(nt):
            for j in range(nphi):
                a = np.float64(tables[t, i, (j - s) % nphi])
                b = np.float64(tables[t, i, (j - s - 1) % nphi])
                out[t, i, j] = (1.0 - frac) * a + frac * b
    return out


@kernel
def add_rows(acc, index, rows):
    """acc[index[t]] += rows[t] for t in order: ``np.add.at`` (the same order of
    additions), without its per-element dispatch."""
    for t in range(rows.shape[0]):
        k = index[t]
        for i in range(rows.shape[1]):
            for j in range(rows.shape[2]):
                acc[k, i, j] += rows[t, i, j]


@kernel
def rotation_sums(g_x, m_x, g_y, m_y, rows, shift):
    """The sums of :func:`fitter.synthesis_match.refine_rotation` for P (target, example)
    pairs: for each interval [s + o, s + o + 1] (o = −1, 0; s = ``shift``) over the overlap
    O = m_x ∧ m_y,s+o ∧ m_y,s+o+1 (y_k: example ``rows[p]`` of ``g_y``, ``m_y`` (R, nt, nφ)
    turned by k whole bins), N, ⟨g_x²⟩, ⟨y_a²⟩, ⟨y_b²⟩, ⟨y_a y_b⟩, ⟨g_x y_a⟩, ⟨g_x y_b⟩ in
    float64. Returns (2, 7, P)."""
    p_n, nt, nphi = g_x.shape
    out = np.zeros((2, 7, p_n))
    for p in range(p_n):
        r = rows[p]
        for k in range(2):
            sa = (shift[p] + k - 1) % nphi
            sb = (sa + 1) % nphi
            n = sxx = caa = cbb = cab = cxa = cxb = 0.0
            for i in range(nt):
                for j in range(nphi):
                    ja, jb = j - sa, j - sb
                    ja += nphi if ja < 0 else 0
                    jb += nphi if jb < 0 else 0
                    if m_x[p, i, j] and m_y[r, i, ja] and m_y[r, i, jb]:
                        x = np.float64(g_x[p, i, j])
                        a = np.float64(g_y[r, i, ja])
                        b = np.float64(g_y[r, i, jb])
                        n += 1.0
                        sxx += x * x
                        caa += a * a
                        cbb += b * b
                        cab += a * b
                        cxa += x * a
                        cxb += x * b
            s = out[k]
            s[0, p], s[1, p], s[2, p], s[3, p], s[4, p], s[5, p], s[6, p] = n, sxx, caa, cbb, cab, cxa, cxb
    return out
