"""The compiled kernels of the chunk's inputs, the fill, the held-out choice, the diffuse
medians and the GGX fit against the numpy forms they replace (docs/benchmarks.md,
"Compiled kernels, bit for bit"): each must give what its numpy form gives, to the bit, on inputs
with the awkward cases (invalid samples, empty texels, odd rasters)."""
import numpy as np
import pytest
from scipy import ndimage

from microfacet import ops
from microfacet.grid import DEFAULT_GRID
from microfacet.tables import SIGMA_GRID
from fitter import baseline_kernels, order_kernels, rotation_kernels, splat_kernels, stencil_kernels
from fitter.diffuse import masked_quantile
from fitter.prior import LobeFit, bin_features, slopes
from fitter.sigma import SigmaLookup
from fitter.splat import Splat, held_out_table_errors, observed_region, splat_and_fill
from fitter.synthesis_match import shape_features
from fitter.validation import sample_folds


def _directions(rng, shape, spread=0.8):
    """Unit vectors (..., 3) in the upper hemisphere, some near the pole and the horizon."""
    xy = rng.uniform(-spread, spread, (*shape, 2))
    xy[..., 0][rng.random(shape) < 0.05] = 0.0
    z = np.sqrt(np.maximum(1.0 - np.sum(xy ** 2, -1), 1e-4))
    v = np.concatenate([xy, z[..., None]], -1)
    return v / np.linalg.norm(v, axis=-1, keepdims=True)


def _chunk(seed=0, q=120, n=23):
    """Half vectors (Q, N, 3), valid (Q, N) with an empty texel, values and weights."""
    rng = np.random.default_rng(seed)
    h = _directions(rng, (q, n))
    valid = rng.random((q, n)) < 0.8
    valid[:, 5] = False
    return rng, h, valid


def test_grid_stencil_is_the_renderers_bilinear_stencil():
    rng, h, _ = _chunk()
    h_t = np.ascontiguousarray(h.transpose(1, 0, 2))
    g = DEFAULT_GRID
    splat = Splat.on_grid(g, h_t)
    idx, w = ops.bilinear_stencil(ops.NP, *g.continuous_coords(h_t), g.n_theta, g.n_phi)
    for k in range(4):
        np.testing.assert_array_equal(splat.idx[..., k], idx[k])
        np.testing.assert_array_equal(splat.w[..., k], np.broadcast_to(w[k], idx[k].shape).astype(np.float32))


def test_disk_stencil_interpolates_linear_functions_inside_the_raster():
    rng, h, _ = _chunk(1)
    raster = 16
    splat = Splat.on_disk(h.transpose(1, 0, 2), raster)
    centres = (np.arange(raster) + 0.5) / raster * 2.0 - 1.0
    cx, cy = np.meshgrid(centres, centres)          # cell c = row * raster + col: (x, y) of its centre
    f = (2.0 * cx - 3.0 * cy + 0.5).ravel()
    inside = np.all(np.abs(h[..., :2]) < 1.0 - 1.0 / raster, -1).T      # not clamped at the edge
    got = np.sum(f[splat.idx] * splat.w, -1)
    want = (2.0 * h[..., 0] - 3.0 * h[..., 1] + 0.5).T
    np.testing.assert_allclose(got[inside], want[inside], atol=1e-5)
    np.testing.assert_allclose(splat.w.sum(-1), 1.0, atol=1e-6)


def test_touched_cells_are_where_a_splat_holds_weight():
    rng, h, valid = _chunk(2)
    splat = Splat.on_grid(DEFAULT_GRID, np.ascontiguousarray(h.transpose(1, 0, 2)))
    _, weights = splat(valid.astype(np.float64), valid.astype(np.float64))
    np.testing.assert_array_equal(splat.touched(valid), weights > 0)
    assert not splat.touched(valid)[5].any()


@pytest.mark.parametrize("close", [0, 1, 2])
def test_observed_region_is_the_closing_of_the_occupied_cells(close):
    rng, h, valid = _chunk(3, q=300)
    raster, g = 32, DEFAULT_GRID
    region = observed_region(g, np.ascontiguousarray(h.transpose(1, 0, 2)), valid, raster, close)
    ij = np.clip(np.floor((h[..., :2] + 1.0) * (0.5 * raster)).astype(int), 0, raster - 1)
    c = g.centre_directions.reshape(-1, 3)
    bins = np.clip(np.floor((c[:, :2] + 1.0) * (0.5 * raster)).astype(int), 0, raster - 1)
    square = np.ones((2 * close + 1,) * 2, bool)
    for t in range(h.shape[1]):
        occ = np.zeros((raster, raster), bool)
        occ[ij[valid[:, t], t, 1], ij[valid[:, t], t, 0]] = True
        if close:      # beyond the edge counts as empty for the dilation, as full for the erosion
            occ = ndimage.binary_erosion(ndimage.binary_dilation(occ, square), square, border_value=1)
        np.testing.assert_array_equal(region[t], occ[bins[:, 1], bins[:, 0]])


def test_sigma_lookup_renumbers_the_cells_it_uses():
    rng = np.random.default_rng(4)
    wi, wo = _directions(rng, (50, 9)), _directions(rng, (9,))
    look = SigmaLookup(DEFAULT_GRID, wi, wo)
    k = np.concatenate([wi, wo[None]], 0)
    idx, w = ops.bilinear_stencil(ops.NP, *SIGMA_GRID.continuous_coords(k), SIGMA_GRID.n_theta, SIGMA_GRID.n_phi)
    used = np.unique(np.stack(idx))
    assert look.S.shape[0] == used.size
    for kk in range(4):
        np.testing.assert_array_equal(used[look.idx[..., kk]], idx[kk].T)
        np.testing.assert_array_equal(look.w[..., kk], np.broadcast_to(w[kk], idx[kk].shape).T)


@pytest.mark.parametrize("shape", [(64, 64), (64, 32), (37, 50), (5, 8)])
def test_push_pull_of_even_levels_is_the_general_one(shape):
    """The even-sided pull and push against the general forms, level by level, to the bit
    (a 5 × 8 raster runs both kinds of level)."""
    rng = np.random.default_rng(5)
    w = (rng.random(shape) < 0.3).astype(np.float32) * rng.random(shape).astype(np.float32)
    vw = (w * rng.random(shape)).astype(np.float32)
    vws, ws, vs, rows = splat_kernels.pyramid(*shape)
    for k in range(1, len(vws)):
        splat_kernels._pull(vw if k == 1 else vws[k - 1], w if k == 1 else ws[k - 1], vws[k], ws[k])
    vws[0][:], ws[0][:] = vw, w
    top = len(vws) - 1
    splat_kernels._unpremultiply(vws[top], ws[top], vs[top])
    for k in range(top - 1, -1, -1):
        splat_kernels._unpremultiply(vws[k], ws[k], vs[k])
        splat_kernels._push(vs[k], ws[k], vs[k + 1], rows[k])
    got = splat_kernels.push_pull(vw[None], w[None])[0]
    np.testing.assert_array_equal(got, vs[0])


def test_held_out_errors_are_the_splatted_tables_errors():
    """The fused cross-validation against its numpy form: the table splatted without
    each fold, looked up at the fold's samples (Σ (scale (prior × r − e))² per fold)."""
    rng, h, valid = _chunk(6, q=160)
    g = DEFAULT_GRID
    h_t = np.ascontiguousarray(h.transpose(1, 0, 2))
    splat, disk = Splat.on_grid(g, h_t), Splat.on_disk(h_t, 64)
    region = observed_region(g, h_t, valid, 32, 1)
    ratio = np.where(valid, rng.lognormal(0.0, 0.3, valid.shape), 0.0)
    weight = np.where(valid, rng.random(valid.shape), 0.0)
    prior, e = rng.random(valid.shape), rng.random(valid.shape)
    scale = np.where(valid, rng.random(valid.shape), 0.0)
    folds = sample_folds(valid.shape[0])
    want = []
    for f in np.unique(folds):
        held = (folds == f)[:, None]
        filled = splat_and_fill(g, splat, disk, ratio, np.where(held, 0.0, weight), region)
        r = splat.gather(np.where(region & (filled > 0), filled, 1.0))
        want.append(np.sum(np.where(held, scale * (prior * r - e), 0.0) ** 2, 0))
    got = held_out_table_errors(g, splat, disk, ratio, weight, folds, region, prior, e, scale)
    np.testing.assert_array_equal(got, np.array(want))
    assert got[:, 5].max() == 0.0 and got.max() > 0


def test_dim_medians_are_the_quantiles_of_the_dim_samples():
    rng = np.random.default_rng(7)
    q, n = 90, 17
    valid = rng.random((q, n)) < 0.85
    valid[:, 3] = False
    rho, spec_y, chroma = rng.random((q, n, 3)), rng.lognormal(0.0, 1.0, (q, n)), rng.random((n, 3))
    spec_y[4, 6] = np.inf
    got = order_kernels.dim_median(rho, valid, spec_y, chroma, 0.25)
    s = np.where(valid, spec_y, np.nan)
    dim = valid & (s <= masked_quantile(s, valid, 0.25))
    resid = rho - np.nan_to_num(s)[..., None] * chroma[None]
    want = np.stack([masked_quantile(resid[..., k], dim, 0.5) for k in range(3)], -1)
    np.testing.assert_array_equal(got, want)
    assert np.isnan(got[3]).all() and np.isfinite(np.delete(got, 3, 0)).all()


def test_fresnel_and_sample_rows_are_numpys():
    rng = np.random.default_rng(8)
    cos_d, eta = rng.uniform(-0.1, 1.1, (40, 13)), rng.uniform(0.9, 30.0, 13)
    np.testing.assert_array_equal(baseline_kernels.fresnel_at_samples(cos_d, eta),
                                  ops.fresnel_normalised(ops.NP, cos_d, eta[None]))
    a, idx = rng.random((40, 13, 3)), rng.integers(0, 40, (7, 13))
    np.testing.assert_array_equal(baseline_kernels.take_rows(a, idx), np.take_along_axis(a, idx[..., None], 0))


def test_normal_equations_sum_in_the_samples_order():
    rng = np.random.default_rng(9)
    jac, r = rng.standard_normal((4, 301)), rng.standard_normal(301)
    jtj, jtr = baseline_kernels._normal_equations(jac, r)
    for i in range(4):
        s = 0.0
        for k in range(301):
            s += jac[i, k] * r[k]
        assert jtr[i] == s
        for j in range(4):
            s = 0.0
            for k in range(301):
                s += jac[i, k] * jac[j, k]
            assert jtj[i, j] == s


def test_lobes_at_common_directions_are_the_lobes_at_samples():
    """The feature-major lobes at the bins against the per-sample kernel on the same
    directions, to the bit, for one and two lobes."""
    rng = np.random.default_rng(10)
    g = DEFAULT_GRID
    feats, cos4 = bin_features(g)
    s, c4 = slopes(g.centre_directions.reshape(-1, 3))
    for k in (1, 2):
        beta = np.abs(rng.random((5, k, 6))) + 0.2
        lobe = LobeFit(beta, np.zeros(5))
        shared = lobe.evaluate_shared(feats, cos4)
        at = lobe.evaluate(np.broadcast_to(s, (5, *s.shape)), np.broadcast_to(c4, (5, *c4.shape)))
        np.testing.assert_array_equal(shared, at)
        ratio, region = rng.random(shared.shape), rng.random(shared.shape) < 0.5
        np.testing.assert_array_equal(lobe.times_ratio(feats, cos4, ratio, region),
                                      np.maximum(np.where(region & (ratio > 0), shared * ratio, shared), 0.0))


def test_sigma_of_repeated_tables_is_that_of_their_distinct_rows():
    """A follower's first σ is looked up from its anchor's table, one GEMM row per anchor
    (fitter.anchors.follower_start): the values of the GEMM over every texel's copy, to
    float32 rounding. Not to the bit: a BLAS may take another kernel for a GEMM of 7 rows
    than for one of 40 (OpenBLAS 0.3.31's Haswell kernels differ by ≤ 3.1e-7 relative),
    so the bound is √K ε₃₂ of the 3072-term sums, and a wrong row would be off by O(1)."""
    rng = np.random.default_rng(11)
    wi, wo = _directions(rng, (60, 40)), _directions(rng, (40,))
    look = SigmaLookup(DEFAULT_GRID, wi, wo)
    tables, rows = rng.random((7, DEFAULT_GRID.size)) ** 4, rng.integers(0, 7, 40)
    for a, b in zip(look(tables, rows=rows), look(tables[rows])):
        np.testing.assert_allclose(a, b, rtol=np.sqrt(DEFAULT_GRID.size) * np.finfo(np.float32).eps)


def test_rotation_kernels_are_the_grids_rotation_and_add_at():
    """The dictionary's turn of each table (fitter.dictionary) is NDFGrid.rotate to the
    bit, whole-bin angles and negative ones included, and its sum over atoms np.add.at's."""
    rng = np.random.default_rng(12)
    g = DEFAULT_GRID
    tables = rng.random((30, *g.shape)).astype(np.float32)
    angle = rng.uniform(-7.0, 7.0, 30).astype(np.float32)
    angle[:4] = np.arange(-1, 3) * 2 * np.pi / g.n_phi
    for a in (angle, -angle.astype(np.float64)):
        np.testing.assert_array_equal(rotation_kernels.rotate_rows(tables, a), g.rotate(tables, a))
    index, rows = rng.integers(0, 5, 30), rng.random((30, *g.shape))
    acc, expected = np.zeros((5, *g.shape)), np.zeros((5, *g.shape))
    rotation_kernels.add_rows(acc, index, rows)
    np.add.at(expected, index, rows)
    np.testing.assert_array_equal(acc, expected)


def test_rotation_sums_are_the_masked_dot_products_of_turned_examples():
    """refine_rotation's seven sums per interval, one pass (fitter.rotation_kernels), against
    the products of the examples turned by whole bins (np.roll), in float64."""
    rng = np.random.default_rng(13)
    g = DEFAULT_GRID
    known_x, known_y = rng.random((20, *g.shape)) < 0.6, rng.random((6, *g.shape)) < 0.8
    gx, _ = shape_features(rng.random((20, *g.shape)) ** 6, known_x)
    gy, _ = shape_features(rng.random((6, *g.shape)) ** 6, known_y)
    rows, shift = rng.integers(0, 6, 20), rng.integers(-150, 150, 20)
    sums = rotation_kernels.rotation_sums(gx, known_x, gy, known_y, rows, shift)
    for p in range(20):
        for k, base in enumerate((-1, 0)):
            ya, yb = (np.roll(gy[rows[p]], shift[p] + base + d, axis=-1).astype(np.float64) for d in (0, 1))
            ma, mb = (np.roll(known_y[rows[p]], shift[p] + base + d, axis=-1) for d in (0, 1))
            o, x = known_x[p] & ma & mb, gx[p].astype(np.float64)
            expected = [o.sum(), (x * x)[o].sum(), (ya * ya)[o].sum(), (yb * yb)[o].sum(),
                        (ya * yb)[o].sum(), (x * ya)[o].sum(), (x * yb)[o].sum()]
            np.testing.assert_allclose(sums[k, :, p], expected, rtol=1e-12)
