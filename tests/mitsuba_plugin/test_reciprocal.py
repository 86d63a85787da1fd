"""The ``reciprocal`` wrapper (mitsuba_plugin.reciprocal): ½ (f(i, o) + f(o, i)) of a
nested BSDF, checked on a reciprocal BSDF (unchanged), on a non-reciprocal one (made
symmetric) and by its sampling weights against the closed-form albedo."""
import drjit as dr
import mitsuba as mi
import numpy as np
import pytest

from plugin_util import make_si, to_vec

#: the test BSDF's f(i, o) = (C0 + C1 cos θ_o) / π: not reciprocal
C0, C1 = 0.2, 0.6


class _CameraWeighted(mi.BSDF):
    """f(i, o) = (C0 + C1 cos θ_o) / π (o the light direction ``wo``), cosine-sampled."""

    def __init__(self, props):
        mi.BSDF.__init__(self, props)
        self.m_components = [mi.BSDFFlags.DiffuseReflection | mi.BSDFFlags.FrontSide]
        self.m_flags = self.m_components[0]

    def _f(self, si, wo):
        cos_i, cos_o = mi.Frame3f.cos_theta(si.wi), mi.Frame3f.cos_theta(wo)
        return dr.select((cos_i > 0) & (cos_o > 0), (C0 + C1 * cos_o) / dr.pi, 0.0)

    def eval(self, ctx, si, wo, active=True):
        return mi.Color3f(self._f(si, wo) * dr.maximum(mi.Frame3f.cos_theta(wo), 0.0))

    def pdf(self, ctx, si, wo, active=True):
        return mi.warp.square_to_cosine_hemisphere_pdf(wo)

    def eval_pdf(self, ctx, si, wo, active=True):
        return self.eval(ctx, si, wo, active), self.pdf(ctx, si, wo, active)

    def sample(self, ctx, si, sample1, sample2, active=True):
        bs = dr.zeros(mi.BSDFSample3f)
        bs.wo = mi.warp.square_to_cosine_hemisphere(sample2)
        bs.pdf = mi.warp.square_to_cosine_hemisphere_pdf(bs.wo)
        bs.eta = 1.0
        bs.sampled_type = +mi.BSDFFlags.DiffuseReflection
        return bs, mi.Color3f(self._f(si, bs.wo) * dr.pi)      # f cos / pdf

    def to_string(self):
        return "CameraWeighted"


@pytest.fixture(scope="module")
def camera_weighted():
    mi.register_bsdf("test_camera_weighted", lambda props: _CameraWeighted(props))
    return {"type": "test_camera_weighted"}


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
