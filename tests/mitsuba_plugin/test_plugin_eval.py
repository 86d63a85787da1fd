"""tabulated_microfacet evaluation: agreement with the numpy model, weak white furnace,
reciprocity, sample weights, and robustness over random directions."""
import drjit as dr
import mitsuba as mi
import numpy as np
import pytest

from microfacet import Material, analytic
from microfacet.brdf import BRDF
from microfacet.grid import NDFGrid, spherical_to_vector
from microfacet.procedural import tabulate_material
from plugin_util import load_bsdf, make_si, mixed_material, save, to_vec

SHAPES = [("ggx", 0.05, 0.05), ("ggx", 0.1, 0.4), ("ggx", 0.8, 0.8), ("beckmann", 0.3, 0.1),
          ("ward", 0.2, 0.5), ("satin2", 0.1, 0.3), ("velvet", 0.4, 0.4), ("velvet", 0.3, 0.6)]


def random_pairs(rng, n, below=False):
    """Random unit direction pairs; with ``below``, over the whole sphere (grazing and
    below-horizon included)."""
    def dirs():
        z = rng.uniform(-1 if below else 0, 1, n)
        phi = rng.uniform(0, 2 * np.pi, n)
        r = np.sqrt(np.maximum(1 - z * z, 0))
        return np.stack([r * np.cos(phi), r * np.sin(phi), z], 1)
    return dirs(), dirs()


def test_plugin_matches_numpy_model(tmp_path, rng):
    """The Dr.Jit plugin and the numpy reference are the same function (texel by texel)."""
    folder = mixed_material(tmp_path / "m")
    m = Material.load(folder)
    n = 20000
    wi, wo = random_pairs(rng, n)
    rows, cols = rng.integers(0, m.height, n), rng.integers(0, m.width, n)
    uv = mi.Point2f(mi.Float((cols + 0.5) / m.width), mi.Float((rows + 0.5) / m.height))
    value = load_bsdf(folder).eval(mi.BSDFContext(), make_si(n, to_vec(wi), uv), to_vec(wo))
    got = np.array(value).T if np.array(value).shape[0] == 3 else np.array(value)
    ref = BRDF(m)(rows, cols, wi, wo) * wo[:, 2:3]
    ok = ref > 1e-6
    assert np.max(np.abs(got[ok] / ref[ok] - 1)) < 2e-3


@pytest.mark.parametrize("kind,au,av", SHAPES)
@pytest.mark.parametrize("theta_i", [0, 30, 60, 80])
def test_weak_white_furnace(kind, au, av, theta_i):
    """∫ D(h) G1(i) / (4 cos θ_i) dω_o = 1 over the sphere of o (Heitz 2014), i.e.
    ∫ D(h) max(0, i·h) dω_h / σ(i) = 1, with σ from the renderer's σ table."""
    m = tabulate_material(kind, au, av, rotation_deg=25.0)
    brdf = BRDF(m)
    fine = NDFGrid(96, 288, 2.0)  # a quadrature much finer than the table
    pts, w, _ = fine.quadrature
    wi = spherical_to_vector(np.radians(theta_i), np.radians(70.0))
    z = np.zeros(len(pts), int)
    d = brdf.ndf(z, z, pts)
    sigma_i = brdf.sigma(np.zeros(1, int), np.zeros(1, int), wi[None])[0]
    integral = np.sum(w * d * np.maximum(pts @ wi, 0)) / sigma_i
    assert integral == pytest.approx(1.0, abs=0.01)


def test_reciprocity_and_sample_weights(tmp_path, rng):
    folder = mixed_material(tmp_path / "m")
    bsdf, ctx = load_bsdf(folder), mi.BSDFContext()
    n = 50000
    wi, wo = random_pairs(rng, n)
    uv = mi.Point2f(mi.Float(rng.uniform(0, 1, n)), mi.Float(rng.uniform(0, 1, n)))
    f_io = np.array(bsdf.eval(ctx, make_si(n, to_vec(wi), uv), to_vec(wo))) / wo[:, 2]
    f_oi = np.array(bsdf.eval(ctx, make_si(n, to_vec(wo), uv), to_vec(wi))) / wi[:, 2]
    ok = (wi[:, 2] > 0.02) & (wo[:, 2] > 0.02)
    assert np.max(np.abs(f_io[:, ok] - f_oi[:, ok]) / np.maximum(f_io[:, ok], 1e-12)) < 1e-4

    si = make_si(n, to_vec(wi), uv)
    bs, weight = bsdf.sample(ctx, si, mi.Float(rng.uniform(size=n)),
                             mi.Point2f(mi.Float(rng.uniform(size=n)), mi.Float(rng.uniform(size=n))))
    value, pdf = bsdf.eval_pdf(ctx, si, bs.wo)
    weight, value, pdf = np.array(weight), np.array(value), np.array(pdf)
    valid = np.array(bs.pdf) > 0
    assert valid.mean() > 0.6  # grazing wi reflect many half vectors below the horizon
    assert np.allclose(np.array(bs.pdf)[valid], pdf[valid], rtol=1e-5)
    assert np.allclose(weight[:, valid], value[:, valid] / pdf[valid], rtol=1e-4, atol=1e-7)


@pytest.mark.parametrize("kind,au,av", [("ggx", 0.05, 0.05), ("velvet", 0.3, 0.6), ("satin2", 0.1, 0.3)])
def test_no_nan_or_inf(tmp_path, rng, kind, au, av):
    folder = save(tabulate_material(kind, au, av, rotation_deg=33, ks=0.5, albedo=(0.2,) * 3),
                  tmp_path / "m")
    bsdf, ctx = load_bsdf(folder), mi.BSDFContext()
    n = 1_000_000
    wi, wo = random_pairs(rng, n, below=True)
    wi[:1000, 2] = 0.0           # exactly grazing
    wo[1000:2000, 2] = 1e-7
    wi, wo = wi / np.linalg.norm(wi, axis=1, keepdims=True), wo / np.linalg.norm(wo, axis=1, keepdims=True)
    si = make_si(n, to_vec(wi))
    value, pdf = bsdf.eval_pdf(ctx, si, to_vec(wo))
    bs, weight = bsdf.sample(ctx, si, mi.Float(rng.uniform(size=n)),
                             mi.Point2f(mi.Float(rng.uniform(size=n)), mi.Float(rng.uniform(size=n))))
    for a in (value, pdf, weight, bs.pdf, bs.wo):
        a = np.array(a)
        assert np.all(np.isfinite(a))
    assert np.all(np.array(value) >= 0) and np.all(np.array(pdf) >= 0)
    below = (wi[:, 2] <= 0) | (wo[:, 2] <= 0)
    assert np.all(np.array(value)[:, below] == 0)
