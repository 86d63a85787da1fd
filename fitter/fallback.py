"""What synthesis cannot reach (docs/method.md §6): the rings of the hemisphere it works on
(:func:`reachable_rings`) and the unsynthesised fill of every other unobserved bin
(:func:`fallback_fill`: linear in φ within a ring, continued in θ across rings).

Rotation about n keeps θ_h, so a ring that no texel observed cannot be filled by any
rotated example; :mod:`fitter.synthesis` leaves such rings to the fallback, and so does
the fitter when synthesis is switched off.
"""
from __future__ import annotations

import numpy as np

from microfacet.grid import NDFGrid
from microfacet.streaming import read_rows, release


def fallback_fill(grid: NDFGrid, tables, observed, *, out=None, chunk: int = 8192):
    """The unsynthesised completion of what synthesis cannot reach.

    Within each ring, every bin not in ``observed`` is interpolated linearly in φ
    (periodically) between the nearest observed bins on either side. A ring with no
    observed bin is filled azimuth by azimuth from the rings that have one: linearly in θ
    between the nearest below and above; beyond the last one (towards the horizon, where
    no view reaches) as an exponential tail in θ through the last two, never rising;
    before the first one (at the pole) as a copy of it. A texel with no observed bin is
    left at 0. Observed bins are kept.

    Parameters
    ----------
    grid : NDFGrid
        The tables' grid.
    tables : array_like, (T, n_theta, n_phi)
        Partial tables (may be np.memmap; read ``chunk`` texels at a time).
    observed : array_like of bool, same shape
        Where ``tables`` is meaningful.
    out : array_like, (T, n_theta, n_phi), optional
        Written in place if given.
    chunk : int
        Texels processed at a time.

    Returns
    -------
    np.ndarray or ``out``
        The filled tables, float32.
    """
    n = len(tables)
    nt, nphi = grid.n_theta, grid.n_phi
    if out is None:
        out = np.empty((n, nt, nphi), np.float32)
    j2 = np.arange(2 * nphi)
    for a in range(0, n, chunk):
        d = read_rows(tables, a, a + chunk, np.float32)
        m = read_rows(observed, a, a + chunk, bool)
        # nearest observed bin before and after each bin, periodic in φ (doubled axis)
        m2 = np.concatenate([m, m], axis=2)
        prev = np.maximum.accumulate(np.where(m2, j2, -1), axis=2)[..., nphi:]
        nxt = np.minimum.accumulate(np.where(m2, j2, 4 * nphi)[..., ::-1], axis=2)[..., ::-1][..., :nphi]
        has = m.any(2)
        prev = np.where(has[..., None], prev, nphi)              # unused where ring empty
        nxt = np.where(has[..., None], nxt, nphi)
        j = np.arange(nphi, 2 * nphi)
        span = np.maximum(nxt + nphi - prev, 1)                  # nxt indexes the first copy
        t = ((j - prev) / span).astype(np.float32)
        vp = np.take_along_axis(d, prev % nphi, axis=2)
        vn = np.take_along_axis(d, nxt % nphi, axis=2)
        along = (1.0 - t) * vp + t * vn
        along = np.where(has[..., None], along, 0.0)
        filled = np.where(has[..., None], along, _continue_rings(grid, along, has))
        out[a:a + chunk] = np.where(m, d, filled)
        release(out[a:a + chunk])
    return out


def _continue_rings(grid, along, has):
    """Values (T, nt, nφ) for the rings without observation (``has`` (T, nt) false), from
    the φ-interpolated rings ``along`` (see :func:`fallback_fill`)."""
    nt = grid.n_theta
    rings = np.arange(nt)
    theta = grid.theta_centres
    below = np.maximum.accumulate(np.where(has, rings, -1), axis=1)
    above = np.minimum.accumulate(np.where(has, rings, nt)[:, ::-1], axis=1)[:, ::-1]
    # the observed ring before the one below: below[below − 1]
    below2 = np.take_along_axis(np.concatenate([np.full((len(has), 1), -1), below], 1),
                                np.maximum(below, 0), axis=1)
    below2 = np.where(below > 0, below2, -1)
    bi, ai, b2 = (np.clip(x, 0, nt - 1) for x in (below, above, below2))
    vb = np.take_along_axis(along, bi[..., None], axis=1)
    va = np.take_along_axis(along, ai[..., None], axis=1)
    v2 = np.take_along_axis(along, b2[..., None], axis=1)
    tb, ta, t2 = theta[bi][..., None], theta[ai][..., None], theta[b2][..., None]
    tr = theta[None, :, None]
    between = vb + (va - vb) * ((tr - tb) / np.maximum(ta - tb, 1e-12))
    # one decay rate per ring pair (azimuthal means): per-azimuth ratios are noisy at the
    # rim, where the last rings are themselves partly interpolated
    mb, m2 = vb.mean(-1, keepdims=True), v2.mean(-1, keepdims=True)
    ratio = np.clip(mb / np.where(m2 > 0, m2, np.inf), 0.0, 1.0)
    tail = np.where((below2 >= 0)[..., None],
                    vb * np.power(ratio, (tr - tb) / np.maximum(tb - t2, 1e-12)), vb)
    inside = ((below >= 0) & (above < nt))[..., None]
    beyond = ((below >= 0) & (above >= nt))[..., None]
    return np.where(inside, between, np.where(beyond, tail, va)).astype(np.float32)


def reachable_rings(observed, min_fraction: float = 0.5, chunk: int = 65536) -> np.ndarray:
    """Rings (n_theta,) that synthesis works on: those where the texels together observed
    at least ``min_fraction`` of the azimuths. Rotation about n keeps θ_h, so a ring that
    nobody observed cannot be filled by any example, and a rim ring seen over a narrow
    arc only is mostly out of reach too; both are left to :func:`fallback_fill`'s tail."""
    union = None
    for a in range(0, len(observed), chunk):
        u = read_rows(observed, a, a + chunk, bool).any(axis=0)
        union = u if union is None else union | u
    return union.mean(axis=1) >= min_fraction
