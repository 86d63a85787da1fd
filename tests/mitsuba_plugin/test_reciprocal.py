"""The ``reciprocal`` wrapper (mitsuba_plugin.reciprocal): ½ (f(i, o) + f(o, i)) of a
nested BSDF, checked on a reciprocal BSDF (unchanged), on a non-reciprocal one (made
symmetric) and by its sampling weights against the closed-form albedo."""
import mitsuba as mi
import numpy as np
import pytest

from plugin_util import CAMERA_WEIGHTED_C0 as C0
from plugin_util import CAMERA_WEIGHTED_C1 as C1
from plugin_util import camera_weighted_bsdf, make_si, to_vec


@pytest.fixture(scope="module")
def camera_weighted():
    return camera_weighted_bsdf()


def _upper(rng, n):
    u, v = rng.random(n), rng.random(n)
    s = np.sqrt(1.0 - u * u)
    return np.stack([s * np.cos(2 * np.pi * v), s * np.sin(2 * np.pi * v), np.maximum(u, 0.02)], -1)


def _f(bsdf, a, b):
    """f(a, b) (camera a, light b) per row, RGB; (n, 3) directions."""
    si = make_si(len(a), to_vec(a))
    v = np.array(bsdf.eval(mi.BSDFContext(), si, to_vec(b)), np.float64).reshape(3, -1).T
    return v / b[:, 2:3]


def test_reciprocal_bsdf_is_unchanged():
    rng = np.random.default_rng(3)
    a, b = _upper(rng, 4000), _upper(rng, 4000)
    nested = {"type": "roughconductor", "distribution": "ggx", "alpha_u": 0.2, "alpha_v": 0.5}
    plain, wrapped = mi.load_dict(nested), mi.load_dict({"type": "reciprocal", "nested": nested})
    f, g = _f(plain, a, b), _f(wrapped, a, b)
    assert np.allclose(g, f, rtol=2e-4, atol=1e-6 * f.max())


def test_non_reciprocal_bsdf_is_made_symmetric(camera_weighted):
    rng = np.random.default_rng(4)
    a, b = _upper(rng, 2000), _upper(rng, 2000)
    plain = mi.load_dict(camera_weighted)
    wrapped = mi.load_dict({"type": "reciprocal", "nested": camera_weighted})
    f_ab, f_ba = _f(plain, a, b), _f(plain, b, a)
    assert np.abs(f_ab - f_ba).max() > 0.1 * f_ab.max()          # the nested one is not
    g_ab, g_ba = _f(wrapped, a, b), _f(wrapped, b, a)
    assert np.allclose(g_ab, g_ba, rtol=1e-5)
    assert np.allclose(g_ab, 0.5 * (f_ab + f_ba), rtol=1e-5)
    assert np.allclose(g_ab[:, 0], (C0 + 0.5 * C1 * (a[:, 2] + b[:, 2])) / np.pi, rtol=1e-5)


@pytest.mark.parametrize("theta_deg", [0.0, 50.0, 80.0])
def test_sampling_weights_give_the_albedo(camera_weighted, theta_deg):
    """E[weight] = ∫ f_r cos θ_o dω = C0 + C1/3 + C1 cos θ_i / 2 for the symmetric part."""
    wrapped = mi.load_dict({"type": "reciprocal", "nested": camera_weighted})
    n = 400_000
    t = np.radians(theta_deg)
    si = make_si(n, [float(np.sin(t)), 0.0, float(np.cos(t))])
    rng = np.random.default_rng(5)
    u = rng.random((3, n)).astype(np.float32)
    bs, w = wrapped.sample(mi.BSDFContext(), si, mi.Float(u[0]), mi.Point2f(u[1], u[2]))
    w = np.array(w, np.float64).reshape(3, -1)[0]
    expected = C0 + C1 / 3.0 + 0.5 * C1 * np.cos(t)
    assert abs(w.mean() - expected) < 4.0 * w.std() / np.sqrt(n) + 1e-6
    assert np.allclose(np.array(wrapped.pdf(mi.BSDFContext(), si, bs.wo)), np.array(bs.pdf), rtol=1e-5)
