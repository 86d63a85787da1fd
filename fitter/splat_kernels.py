"""Compiled kernels of :mod:`fitter.splat`: splatting, push-pull and the fill of the
ratio table, one texel at a time (numba, compiled once and cached on disk).

The numpy forms of these steps make a pass over (N, bins) and (N, raster²) arrays per
operation, and at 2048 texels those arrays are tens of MiB; here each texel's bins,
raster and pyramid stay in the cache. The arithmetic is that of the numpy forms (the
push-pull in float32, the sums in float64); only the order of the sums differs.

Layouts: a stencil is (N, Q, 4) cell indices (int32, local to the texel's grid) and
weights (float32); per-sample values and weights are texel-major, (N, Q): the fit holds
them sample-major, (Q, N), but a kernel that walks one texel's samples down a (Q, N)
array jumps N × 8 bytes per sample, and at the power-of-two N of the default chunks
every jump lands in the same cache set (:func:`transposed` turns one into the other).
"""
from __future__ import annotations

import numpy as np

from .jit import kernel

#: Tile edge of :func:`transposed`: both tiles' rows stay in the L1 cache.
_TILE = 64


@kernel
def transposed(a):
    """``a.T`` of a 2-D float64 array as a new C-contiguous array, tile by tile (numpy's
    copy of a transposed view walks one side with a large stride)."""
    r, c = a.shape
    out = np.empty((c, r))
    for i0 in range(0, r, _TILE):
        for j0 in range(0, c, _TILE):
            for i in range(i0, min(i0 + _TILE, r)):
                for j in range(j0, min(j0 + _TILE, c)):
                    out[j, i] = a[i, j]
    return out


def texel_major(a):
    """Per-sample values (Q, N), as the fit holds them, texel-major (N, Q) float64, as
    the kernels take them."""
    return transposed(np.asarray(a, np.float64))


@kernel
def _accumulate(idx, w, values, weights, t, num, den):
    """Texel ``t``'s weighted splat into ``num`` (Σ w v) and ``den`` (Σ w)."""
    for q in range(idx.shape[1]):
        wq = weights[t, q]
        if wq == 0.0:
            continue
        vq = values[t, q]
        for k in range(4):
            a = w[t, q, k] * wq
            c = idx[t, q, k]
            den[c] += a
            num[c] += a * vq


@kernel
def splat_sums(idx, w, values, weights, size):
    """Weighted means (0 where no weight) and summed weights, (N, size) each."""
    n = idx.shape[0]
    mean, den = np.zeros((n, size)), np.zeros((n, size))
    num = np.empty(size)
    for t in range(n):
        num[:] = 0.0
        _accumulate(idx, w, values, weights, t, num, den[t])
        for c in range(size):
            if den[t, c] > 0.0:
                mean[t, c] = num[c] / max(den[t, c], 1e-300)
    return mean, den


@kernel
def gather(idx, w, tables):
    """Flat tables (N, size) interpolated at the samples with the stencil: (N, Q)."""
    n, q = idx.shape[0], idx.shape[1]
    out = np.empty((n, q))
    for t in range(n):
        for j in range(q):
            s = 0.0
            for k in range(4):
                s += tables[t, idx[t, j, k]] * w[t, j, k]
            out[t, j] = s
    return out


# -- push-pull (Gortler et al. 1996) on one texel's raster, float32 ------------------------------
# The pyramid's buffers are made once per call (:func:`pyramid`) and reused for every
# texel: allocating each level's arrays per texel cost as much as the arithmetic.
@kernel
def pyramid(na, nb):
    """Buffers of push-pull on an ``na`` × ``nb`` raster, finest level first: per level
    the premultiplied values, the weights, the filled values and the rows of the
    upsampling from the level below (the coarsest level's are unused)."""
    ma, mb = (na + 1) // 2, (nb + 1) // 2
    vws, ws = [np.empty((na, nb), np.float32)], [np.empty((na, nb), np.float32)]
    vs, rows = [np.empty((na, nb), np.float32)], [np.empty((na, mb), np.float32)]
    while na > 1 and nb > 1:
        na, nb = ma, mb
        ma, mb = (na + 1) // 2, (nb + 1) // 2
        vws.append(np.empty((na, nb), np.float32))
        ws.append(np.empty((na, nb), np.float32))
        vs.append(np.empty((na, nb), np.float32))
        rows.append(np.empty((na, mb), np.float32))
    return vws, ws, vs, rows


@kernel
def _unpremultiply(vw, w, v):
    for i in range(vw.shape[0]):
        for j in range(vw.shape[1]):
            v[i, j] = vw[i, j] / max(w[i, j], np.float32(1e-30)) if w[i, j] > 0 else np.float32(0.0)


@kernel
def _pull(vw, w, cvw, cw):
    """The next level down into ``cvw``, ``cw``: 2 × 2 block sums (zero beyond odd
    edges), weights clamped to 1 and the values rescaled with them."""
    na, nb = vw.shape
    ma, mb = cvw.shape
    for i in range(ma):
        for j in range(mb):
            ws, vs = np.float32(0.0), np.float32(0.0)
            for di, dj in ((0, 0), (1, 0), (0, 1), (1, 1)):
                a, b = 2 * i + di, 2 * j + dj
                if a < na and b < nb:
                    ws += w[a, b]
                    vs += vw[a, b]
            clamp = min(ws, np.float32(1.0))
            cw[i, j] = clamp
            cvw[i, j] = vs * (clamp / max(ws, np.float32(1e-30)))


@kernel
def _push(v, w, coarse, rows):
    """``v`` (weights ``w``) blended in place towards the bilinear upsampling of
    ``coarse`` (linear between cell centres, edges clamped; rows first, then columns)."""
    na, nb = v.shape
    ma, mb = coarse.shape
    for i in range(na):
        c = i // 2
        o = max(c - 1, 0) if i % 2 == 0 else min(c + 1, ma - 1)
        for j in range(mb):
            rows[i, j] = np.float32(0.75) * coarse[c, j] + np.float32(0.25) * coarse[o, j]
    for i in range(na):
        for j in range(nb):
            c = j // 2
            o = max(c - 1, 0) if j % 2 == 0 else min(c + 1, mb - 1)
            up = np.float32(0.75) * rows[i, c] + np.float32(0.25) * rows[i, o]
            v[i, j] = w[i, j] * v[i, j] + (np.float32(1.0) - w[i, j]) * up


# The same two steps where the finer level's sides are even (every level of a
# power-of-two raster, as FILL_RASTER is): no edge is odd, so the loops need no bounds
# tests or per-cell parity, and they run 2-5 times as fast. Same arithmetic in the same
# order, so the same float32 results (tests/fitter/test_compiled_kernels.py).
@kernel
def _pull_even(vw, w, cvw, cw):
    """:func:`_pull` of an even-sided level."""
    ma, mb = cvw.shape
    for i in range(ma):
        w0, w1, v0, v1 = w[2 * i], w[2 * i + 1], vw[2 * i], vw[2 * i + 1]
        for j in range(mb):
            b = 2 * j
            ws = ((w0[b] + w1[b]) + w0[b + 1]) + w1[b + 1]
            vs = ((v0[b] + v1[b]) + v0[b + 1]) + v1[b + 1]
            clamp = min(ws, np.float32(1.0))
            cw[i, j] = clamp
            cvw[i, j] = vs * (clamp / max(ws, np.float32(1e-30)))


@kernel(inline="always")
def _blend(v, w, j, up):
    v[j] = w[j] * v[j] + (np.float32(1.0) - w[j]) * up


@kernel
def _push_even(v, w, coarse, rows):
    """:func:`_push` into an even-sided level: column 2m + 1 of a row blends towards
    ¾ row[m] + ¼ row[m + 1], column 2m + 2 towards ¾ row[m + 1] + ¼ row[m]."""
    na, nb = v.shape
    ma, mb = coarse.shape
    q, h = np.float32(0.75), np.float32(0.25)
    row = rows[0]
    for i in range(na):
        c = i // 2
        o = max(c - 1, 0) if i % 2 == 0 else min(c + 1, ma - 1)
        cc, co, vi, wi = coarse[c], coarse[o], v[i], w[i]
        for j in range(mb):
            row[j] = q * cc[j] + h * co[j]
        _blend(vi, wi, 0, q * row[0] + h * row[0])
        for m in range(mb - 1):
            _blend(vi, wi, 2 * m + 1, q * row[m] + h * row[m + 1])
            _blend(vi, wi, 2 * m + 2, q * row[m + 1] + h * row[m])
        _blend(vi, wi, nb - 1, q * row[mb - 1] + h * row[mb - 1])


@kernel(inline="always")
def _even(a):
    return a.shape[0] % 2 == 0 and a.shape[1] % 2 == 0


@kernel
def _push_pull_levels(vws, ws, vs, rows):
    """Push-pull of the raster in ``vws[0]``, ``ws[0]`` (premultiplied values, weights):
    the filled values in ``vs[0]``."""
    top = len(vws) - 1
    for k in range(1, top + 1):
        if _even(vws[k - 1]):
            _pull_even(vws[k - 1], ws[k - 1], vws[k], ws[k])
        else:
            _pull(vws[k - 1], ws[k - 1], vws[k], ws[k])
    _unpremultiply(vws[top], ws[top], vs[top])
    for k in range(top - 1, -1, -1):
        _unpremultiply(vws[k], ws[k], vs[k])
        if _even(vs[k]):
            _push_even(vs[k], ws[k], vs[k + 1], rows[k])
        else:
            _push(vs[k], ws[k], vs[k + 1], rows[k])
    return vs[0]


@kernel
def push_pull(vw, w):
    """Push-pull of N rasters (N, a, b) of premultiplied values (float32)."""
    out = np.empty_like(vw)
    vws, ws, vs, rows = pyramid(vw.shape[1], vw.shape[2])
    for t in range(vw.shape[0]):
        vws[0][:] = vw[t]
        ws[0][:] = w[t]
        out[t] = _push_pull_levels(vws, ws, vs, rows)
    return out


# -- the ratio table of fitter.splat.splat_and_fill ------------------------------------------------
@kernel
def _disk_raster(num, den, full, vw, wr):
    """The disk raster's means and weights min(Σw / ``full``, 1) into ``vw``, ``wr``,
    premultiplied, float32, as push-pull takes them."""
    raster = vw.shape[0]
    for i in range(raster):
        for j in range(raster):
            c = i * raster + j
            d = den[c]
            wc = np.float32(min(max(d / full, 0.0), 1.0))
            v = np.float32(num[c] / max(d, 1e-300)) if d > 0.0 and wc > 0 else np.float32(0.0)
            wr[i, j] = wc
            vw[i, j] = v * wc


@kernel
def _fill_texel(pidx, pw, didx, dw, values, weights, t, region_t, full, num, den, buf):
    """Texel ``t``'s splat into the bins (``num``, ``den``: Σ w v and Σ w) and, where a bin
    of ``region_t`` holds less weight than ``full``, the disk raster filled by push-pull
    (``buf``: cnum, cden and :func:`pyramid`'s buffers); the filled raster, flat (stale
    where no bin is thin: then no bin reads it)."""
    cnum, cden, vws, ws, vs, rows = buf
    num[:] = 0.0
    den[:] = 0.0
    _accumulate(pidx, pw, values, weights, t, num, den)
    for b in range(num.shape[0]):
        if region_t[b] and den[b] < full:
            cnum[:] = 0.0
            cden[:] = 0.0
            _accumulate(didx, dw, values, weights, t, cnum, cden)
            _disk_raster(cnum, cden, full, vws[0], ws[0])
            return _push_pull_levels(vws, ws, vs, rows).ravel()
    return vs[0].ravel()


@kernel(inline="always")
def _bin_value(num, den, filled, lut_idx, lut_w, full, b):
    """Bin ``b``'s value: its own mean, blended towards the filled raster's value at its
    centre as its summed weight falls below ``full``."""
    d = den[b]
    polar = num[b] / max(d, 1e-300) if d > 0.0 else 0.0
    wb = min(d / full, 1.0)
    fill = 0.0
    if wb < 1.0:
        for k in range(4):
            fill += filled[lut_idx[b, k]] * lut_w[b, k]
    return wb * polar + (1.0 - wb) * fill


@kernel
def _fill_buffers(size, raster):
    """Scratch of :func:`_fill_texel`: the bins' sums, the raster's, the pyramid."""
    vws, ws, vs, rows = pyramid(raster, raster)
    return (np.empty(size), np.empty(size),
            (np.empty(raster * raster), np.empty(raster * raster), vws, ws, vs, rows))


@kernel
def splat_and_fill(pidx, pw, didx, dw, values, weights, lut_idx, lut_w, region, raster, full):
    """Per texel: ``values`` (N, Q) splatted with ``weights`` into the grid's bins
    (stencil ``pidx``, ``pw``) and onto the disk raster (``didx``, ``dw``); the raster
    filled by push-pull and interpolated at the bin centres (``lut_idx``, ``lut_w``:
    (size, 4)); each bin blends from its own mean towards the filled value as its
    summed weight falls below ``full`` (fitter.splat.FULL_WEIGHT). Only the bins of
    ``region`` (N, size) are filled (the others are 0): the fit uses no other, and a
    texel with no bin below ``full`` there needs no push-pull. Returns (N, size)."""
    n, size = region.shape
    out = np.zeros((n, size))
    num, den, buf = _fill_buffers(size, raster)
    for t in range(n):
        filled = _fill_texel(pidx, pw, didx, dw, values, weights, t, region[t], full, num, den, buf)
        for b in range(size):
            if region[t, b]:
                out[t, b] = _bin_value(num, den, filled, lut_idx, lut_w, full, b)
    return out


@kernel
def held_out_table_errors(pidx, pw, didx, dw, ratio, weights, folds, fold_ids, lut_idx, lut_w, region, raster,
                          full, prior, e, scale):
    """The held-out errors (F, N) of :func:`fitter.validation.held_out_errors`' table: per
    texel and fold f of ``fold_ids`` (F,), ``ratio`` splatted and filled as
    :func:`splat_and_fill` does with the weights of the samples of fold f (``folds``
    (Q,)) set to 0, the ratio table (1 outside ``region`` and where the fill is not
    positive) interpolated at the held-out samples, and Σ (scale (prior × that − e))²
    over them. Per-sample arrays (N, Q), texel-major. The table is evaluated only at the
    held-out samples' cells; the result is that of the numpy form to the bit."""
    n, size = region.shape
    q = ratio.shape[1]
    out = np.zeros((fold_ids.size, n))
    num, den, buf = _fill_buffers(size, raster)
    w_fold = np.empty((1, q))
    for t in range(n):
        for f in range(fold_ids.size):
            for j in range(q):
                w_fold[0, j] = 0.0 if folds[j] == fold_ids[f] else weights[t, j]
            filled = _fill_texel(pidx[t:t + 1], pw[t:t + 1], didx[t:t + 1], dw[t:t + 1], ratio[t:t + 1], w_fold, 0,
                                 region[t], full, num, den, buf)
            err = 0.0
            for j in range(q):
                if folds[j] != fold_ids[f]:
                    continue
                s = 0.0
                for k in range(4):
                    b = pidx[t, j, k]
                    v = _bin_value(num, den, filled, lut_idx, lut_w, full, b) if region[t, b] else 0.0
                    s += (v if v > 0.0 else 1.0) * pw[t, j, k]
                d = scale[t, j] * (prior[t, j] * s - e[t, j])
                err += d * d
            out[f, t] = err
    return out
