"""The compiled kernels of the shape prior (fitter/lobe_kernels.py) against the numpy
forms of their formulas: the texel-major kernels must give what the formulas give, the
misfits to the bit (their sums run in the same order as numpy's over the sample axis)."""
import numpy as np
import pytest

from fitter import lobe_kernels as K
from fitter.splat_kernels import transposed
from fitter.prior import LOBE_WEIGHT_POWER, lobe_misfit, noise_misfit


def _samples(n=37, q=53, seed=0):
    """(Q, N) estimates with non-positive and NaN entries, fits, weights with zeros."""
    rng = np.random.default_rng(seed)
    e = rng.lognormal(0.0, 2.0, (q, n)) * np.where(rng.random((q, n)) < 0.15, -1.0, 1.0)
    e[rng.random((q, n)) < 0.05] = 0.0
    e[3, 4] = np.nan
    e_fit = e * rng.lognormal(0.0, 0.3, (q, n))
    weight = rng.random((q, n)) * (rng.random((q, n)) > 0.2)
    return e, e_fit, weight


def _numpy_residuals(e, e_fit, weight):
    """W = weight (E/E_max)^p and r = Ê/E − 1 over E > 0, as (Q, N) numpy."""
    pos = e > 0
    emax = np.max(np.where(pos, e, 0.0), axis=0, keepdims=True)
    w = np.where(pos, weight * (np.where(pos, e, 0.0) / np.maximum(emax, 1e-300)) ** LOBE_WEIGHT_POWER, 0.0)
    r = np.where(pos, e_fit / np.where(pos, e, 1.0) - 1.0, 0.0)
    return w, r


@pytest.mark.parametrize("shape", [(1, 1), (65, 130), (400, 77)])
def test_transposed_is_the_transpose(shape):
    a = np.random.default_rng(1).random(shape)
    t = transposed(a)
    assert t.flags.c_contiguous
    np.testing.assert_array_equal(t, a.T)


def test_misfits_are_their_formulas_to_the_bit():
    e, e_fit, weight = _samples()
    with np.errstate(invalid="ignore"):
        w, r = _numpy_residuals(e, e_fit, weight)
    misfit = np.sum(w * r * r, 0) / np.maximum(np.sum(w, 0), 1e-300)
    wp = np.sqrt(w[1:] * w[:-1])
    noise = 0.5 * np.sum(wp * (r[1:] - r[:-1]) ** 2, 0) / np.maximum(np.sum(wp, 0), 1e-300)
    np.testing.assert_array_equal(lobe_misfit(e.T, e_fit.T, weight.T), misfit)
    np.testing.assert_array_equal(noise_misfit(e, e_fit, weight), noise)
    assert np.all(misfit > 0) and np.all(noise > 0)


def test_normal_equations_are_the_weighted_least_squares():
    """Xᵀ W X and Xᵀ W y of y = (E cos⁴)^(−½), W = weight E cos⁴ (E/E_max)^p over E > 0."""
    e, _, weight = _samples(seed=2)
    rng = np.random.default_rng(3)
    n, q = e.shape[1], e.shape[0]
    slopes = rng.normal(size=(n, q, 2))
    sx, sy = slopes[..., 0], slopes[..., 1]
    feats = np.stack([np.ones_like(sx), sx, sy, sx * sx, sy * sy, sx * sy], -1)
    cos4 = rng.uniform(0.05, 1.0, (n, q))
    e_t, w_t = e.T.copy(), weight.T.copy()
    for power in (1.0, 2.0):
        m, b, wsum, y_min = K.lobe_normal_equations(e_t, w_t, slopes, cos4, power)
        with np.errstate(invalid="ignore", divide="ignore"):
            pos = e_t > 0
            emax = np.max(np.where(pos, e_t, 0.0), 1, keepdims=True)
            w = np.where(pos, w_t * e_t * cos4 * (np.where(pos, e_t, 0.0) / emax) ** power, 0.0)
            y = np.where(pos, 1.0 / np.sqrt(np.where(pos, e_t * cos4, 1.0)), 0.0)
        np.testing.assert_allclose(m, np.einsum("tj,tjr,tjc->trc", w, feats, feats), rtol=1e-12, atol=1e-12)
        np.testing.assert_allclose(b, np.einsum("tj,tjr,tj->tr", w, feats, y), rtol=1e-12, atol=1e-12)
        np.testing.assert_allclose(wsum, w.sum(1), rtol=1e-12)
        np.testing.assert_array_equal(y_min, np.min(np.where(w > 0, y, np.inf), 1))
