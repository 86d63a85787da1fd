"""The analytic baselines of docs/method.md §7 (fitter.baselines) and the ``ward`` BSDF."""
from __future__ import annotations

from types import SimpleNamespace

import drjit as dr
import mitsuba as mi
import numpy as np
import pytest

from fitter.baseline_capture import fit_baselines
from fitter.baselines import AnisotropicWard, IsotropicWard, ward_lobe
from fitter.ggx_baseline import AnisotropicGGX
from microfacet.ward_maps import WardMaps
from material_roundtrip.metrics import psnr
from fitter.samples import reference_samples
from microfacet.brdf import BRDF
from microfacet.errors import FormatError
from microfacet.procedural import tabulate_material
from microfacet.reference import test_manifest


def _manifest(texels=(4, 4)):
    return test_manifest(texels=texels, lights=(14, 14))


def _radiance_psnr(samples, rho_pred):
    c = samples.wi[..., 2:3]
    return psnr(samples.rho * c, rho_pred * c)


def _angle_diff(a, b, period=np.pi):
    d = np.mod(a - b, period)
    return np.minimum(d, period - d)


def test_ggx_baseline_recovers_anisotropic_ggx():
    """A tabulated anisotropic GGX in a checker of orientations is in the GGX family:
    the fit must find its roughness, orientation, colours and η."""
    m = _manifest()
    gt = tabulate_material("ggx", 0.12, 0.35, rotation_deg=25.0, eta=1.6, ks=(0.4, 0.3, 0.2),
                           albedo=(0.2, 0.3, 0.1), texels=(4, 4), pattern="checker", squares=2)
    s = reference_samples(m, gt)
    b = AnisotropicGGX().fit(s)
    p = b.params_
    # α_u < α_v in the ground truth, the fit may swap the axes with a quarter turn
    lo, hi = np.minimum(p["alpha_u"], p["alpha_v"]), np.maximum(p["alpha_u"], p["alpha_v"])
    assert np.allclose(lo, 0.12, rtol=0.05) and np.allclose(hi, 0.35, rtol=0.05)
    widest = np.where(p["alpha_u"] > p["alpha_v"], p["angle"], p["angle"] + np.pi / 2)
    true_widest = gt.rotation[s.rows, s.cols] + np.pi / 2          # the v axis of the table
    assert np.degrees(_angle_diff(widest, true_widest)).max() < 2.0
    assert np.allclose(p["ks"], [0.4, 0.3, 0.2], rtol=0.03)
    assert np.allclose(p["albedo"], [0.2, 0.3, 0.1], atol=0.01)
    assert np.abs(p["eta"] - 1.6).max() < 0.1
    assert _radiance_psnr(s, b.predict(s.wi, s.wo)) > 45.0


def test_ggx_fit_holds_a_given_eta_per_texel_in_every_chunk():
    """``AnisotropicGGX(eta=...)`` holds η per texel (here 1.6, the truth, in half the
    texels and 6, beyond the free fit's range, in the others), across chunks: at the true
    η the roughness and k_s are found as with η free; at the wrong one the fit is worse."""
    m = _manifest()
    gt = tabulate_material("ggx", 0.12, 0.35, rotation_deg=25.0, eta=1.6, ks=(0.4, 0.3, 0.2),
                           albedo=(0.2, 0.3, 0.1), texels=(4, 4), pattern="checker", squares=2)
    s = reference_samples(m, gt)
    held = np.where(np.arange(s.wi.shape[1]) % 2 == 0, 1.6, 6.0)
    b = AnisotropicGGX(eta=held, chunk=5).fit(s)
    p, right = b.params_, held == 1.6
    assert np.allclose(p["eta"], held)
    lo, hi = np.minimum(p["alpha_u"], p["alpha_v"]), np.maximum(p["alpha_u"], p["alpha_v"])
    assert np.allclose(lo[right], 0.12, rtol=0.05) and np.allclose(hi[right], 0.35, rtol=0.05)
    assert np.allclose(p["ks"][right], [0.4, 0.3, 0.2], rtol=0.03)
    assert b.rss_[~right].min() > 10 * b.rss_[right].max()


def test_ggx_fit_from_a_start_needs_no_grid_search_and_finds_the_same_lobe():
    """``AnisotropicGGX(start=θ)`` runs Levenberg–Marquardt from θ instead of the grid
    search (an anchor's follower starts from its anchor's lobe, fitter.anchors): from a
    start near the lobe (α 5 % off, ψ 0.1 rad, η 1.5) it reaches the grid-started fit; a
    start in another basin (a quarter turn off) stays there, so the start is used; rows
    of NaN search the grid."""
    m = _manifest()
    gt = tabulate_material("ggx", 0.12, 0.35, rotation_deg=25.0, eta=1.6, ks=(0.4, 0.3, 0.2),
                           albedo=(0.2, 0.3, 0.1), texels=(4, 4), pattern="checker", squares=2)
    s = reference_samples(m, gt)
    cold = AnisotropicGGX().fit(s)
    near = cold.theta_ + np.array([np.log(1.05), -np.log(1.05), 0.1, 0.0])
    near[:, 3] = np.log(0.5)
    warm = AnisotropicGGX(start=near).fit(s)
    assert np.allclose(warm.params_["albedo"], cold.params_["albedo"], atol=1e-4)
    assert np.allclose(warm.params_["ks"], cold.params_["ks"], rtol=1e-3)
    assert np.degrees(_angle_diff(warm.params_["angle"], cold.params_["angle"])).max() < 0.5
    turned = cold.theta_ + np.array([0.0, 0.0, np.pi / 2, 0.0])
    stuck = AnisotropicGGX(start=turned, max_iter=2).fit(s)
    assert stuck.rss_.min() > 10 * cold.rss_.max()
    half = np.where(np.arange(len(near))[:, None] % 2 == 0, turned, np.nan)
    mixed = AnisotropicGGX(start=half, max_iter=2).fit(s)
    assert np.array_equal(mixed.rss_[1::2], AnisotropicGGX(max_iter=2).fit(s).rss_[1::2])
    assert mixed.rss_[::2].min() > 10 * cold.rss_.max()
    with pytest.raises(ValueError, match="start must be"):
        AnisotropicGGX(start=near[:3]).fit(s)


def test_lobe_axes_is_the_ggx_form_of_a_lobe():
    """A lobe X·β = y₀ (1 + sᵀAs), A = R(ψ) diag(1/α_u², 1/α_v²) R(ψ)ᵀ, has the GGX axes
    (α_u, α_v, ψ) back, α_u the wider, ψ in [0, π)."""
    from fitter.prior import lobe_axes
    au, av, psi, y0 = np.array([0.3, 0.2, 0.05]), np.array([0.1, 0.2, 0.04]), np.array([0.4, 2.9, 1.2]), 2.0
    c, s = np.cos(psi), np.sin(psi)
    a00 = c * c / au ** 2 + s * s / av ** 2
    a11 = s * s / au ** 2 + c * c / av ** 2
    a01 = c * s * (1 / au ** 2 - 1 / av ** 2)
    beta = y0 * np.column_stack([np.ones(3), np.zeros(3), np.zeros(3), a00, a11, 2 * a01])
    u, v, angle = lobe_axes(beta)
    assert np.allclose(u, au) and np.allclose(v, av)
    aniso = au != av
    assert np.allclose(_angle_diff(angle[aniso], psi[aniso]), 0.0, atol=1e-9)
    assert ((angle >= 0) & (angle < np.pi)).all()


def _ward_samples(texels=(4, 4), seed=0):
    """Samples made from Ward's formula itself, tangent rotations spread over [0, π)."""
    m = _manifest(texels)
    s0 = reference_samples(m, tabulate_material("ggx", 0.2, texels=texels))   # the geometry
    n = s0.wi.shape[1]
    truth = dict(alpha_u=np.full(n, 0.08), alpha_v=np.full(n, 0.3), angle=np.linspace(0.2, 2.8, n),
                 ks=np.array([0.3, 0.25, 0.2]), albedo=np.array([0.1, 0.2, 0.3]))
    g = ward_lobe(s0.wi, s0.wo, truth["alpha_u"], truth["alpha_v"], truth["angle"])
    rho = truth["albedo"] / np.pi + truth["ks"] * g[..., None]
    return SimpleNamespace(rows=s0.rows, cols=s0.cols, wi=s0.wi, wo=s0.wo, rho=rho,
                           valid=s0.valid), truth


def test_ward_baselines_recover_ward_lobes():
    """Ward samples are fitted back (anisotropic, with the tangent rotation), and the
    isotropic Ward is much worse on them."""
    s, t = _ward_samples()
    aniso = AnisotropicWard().fit(s)
    p = aniso.params_
    swap = p["alpha_u"] < p["alpha_v"]
    a_sharp = np.where(swap, p["alpha_u"], p["alpha_v"])
    a_wide = np.where(swap, p["alpha_v"], p["alpha_u"])
    assert np.allclose(a_sharp, 0.08, rtol=0.03) and np.allclose(a_wide, 0.3, rtol=0.03)
    psi = np.where(swap, p["angle"], p["angle"] - np.pi / 2)
    assert np.degrees(_angle_diff(psi, t["angle"])).max() < 1.0
    assert np.allclose(p["ks"], t["ks"], rtol=0.02) and np.allclose(p["albedo"], t["albedo"], atol=0.005)
    iso = IsotropicWard().fit(s)
    assert np.all(iso.rss_ > 10 * aniso.rss_)
    assert np.allclose(iso.params_["alpha_u"], iso.params_["alpha_v"])


def test_fit_is_vectorised_and_chunked_consistently():
    """Chunking over texels changes nothing, and samples marked invalid are ignored
    (even absurd ones)."""
    s, t = _ward_samples((4, 2))
    a = AnisotropicWard(chunk=64).fit(s)
    b = AnisotropicWard(chunk=3).fit(s)
    for k in a.params_:
        assert np.allclose(a.params_[k], b.params_[k], rtol=1e-6, atol=1e-9)
    bad = np.random.default_rng(0).random(s.valid.shape) < 0.1
    s2 = SimpleNamespace(rows=s.rows, cols=s.cols, wi=s.wi, wo=s.wo,
                         rho=np.where(bad[..., None], 1e3, s.rho), valid=s.valid & ~bad)
    c = AnisotropicWard(chunk=64).fit(s2)
    for k in ("alpha_u", "alpha_v", "ks", "albedo"):
        assert np.allclose(c.params_[k], a.params_[k], rtol=0.01, atol=1e-3), k


def test_ggx_baseline_material_renders_the_same_brdf(tmp_path):
    """The GGX baseline's material folder (tabulated GGX, 2% roughness steps) reproduces
    the analytic baseline through the numpy reference BRDF of the plugin's model."""
    m = _manifest()
    gt = tabulate_material("satin2", 0.3, 0.12, texels=(4, 4), ks=0.4, albedo=(0.3, 0.1, 0.1),
                           pattern="checker", squares=2)
    s = reference_samples(m, gt)
    b = AnisotropicGGX().fit(s)
    mat = b.to_material(4, 4)
    mat.save(tmp_path / "ggx")
    tab = BRDF(type(mat).load(tmp_path / "ggx"))(s.rows[None], s.cols[None], s.wi,
                                                   np.broadcast_to(s.wo, s.wi.shape))
    c = s.wi[..., 2:3]
    assert psnr(b.predict(s.wi, s.wo) * c, tab * c) > 40.0


def test_all_baselines_fail_on_a_two_lobe_satin():
    """The claim the comparisons test (docs/method.md §7): no single analytic lobe fits the
    two-lobe satin well, while each fits its own family."""
    m = _manifest()
    gt = tabulate_material("satin2", 0.3, 0.12, texels=(4, 4), ks=0.4, albedo=(0.3, 0.1, 0.1))
    s = reference_samples(m, gt)
    fits = fit_baselines(s)
    for name, model in fits.items():
        assert _radiance_psnr(s, model.predict(s.wi, s.wo)) < 35.0, name


def test_ward_maps_roundtrip_and_errors(tmp_path):
    h, w = 2, 3
    maps = WardMaps(np.full((h, w, 3), 0.2), np.full((h, w, 3), 0.1), np.full((h, w), 0.1),
                    np.full((h, w), 0.3), np.zeros((h, w)))
    maps.save(tmp_path / "w")
    back = WardMaps.load(tmp_path / "w")
    assert np.allclose(back.alpha_v, 0.3)
    (tmp_path / "w" / "ward.json").write_text("{")
    with pytest.raises(FormatError, match="ward.json: not valid JSON"):
        WardMaps.load(tmp_path / "w")
    (tmp_path / "w" / "ward.json").write_text('{"format": "other"}')
    with pytest.raises(FormatError, match=r"ward.json: not a Ward parameter file \(format 'other'\)$"):
        WardMaps.load(tmp_path / "w")
    with pytest.raises(FormatError, match="missing"):
        WardMaps.load(tmp_path / "nothing")


def _ward_bsdf(tmp_path, angle):
    h, w = 1, 2
    WardMaps(np.array([[[0.1, 0.2, 0.3], [0.0, 0.0, 0.0]]]), np.full((h, w, 3), 0.5),
             np.array([[0.1, 0.2]]), np.array([[0.3, 0.05]]), np.full((h, w), angle)).save(tmp_path / "w")
    return mi.load_dict({"type": "ward", "filename": str(tmp_path / "w")})


def _dirs(rng, n):
    v = rng.normal(size=(n, 3))
    v[:, 2] = np.abs(v[:, 2]) + 0.05
    return v / np.linalg.norm(v, axis=1, keepdims=True)


def test_ward_plugin_matches_numpy_lobe(tmp_path, rng):
    """The Dr.Jit ward BSDF evaluates the same BRDF as fitter.baselines (cos included)."""
    angle = 0.7
    bsdf = _ward_bsdf(tmp_path, angle)
    n = 2000
    wi, wo = _dirs(rng, n), _dirs(rng, n)
    for col, (au, av, alb) in enumerate([(0.1, 0.3, [0.1, 0.2, 0.3]), (0.2, 0.05, [0, 0, 0])]):
        si = dr.zeros(mi.SurfaceInteraction3f, n)
        si.wi = mi.Vector3f(wo.T.astype(np.float32))
        si.uv = mi.Point2f((col + 0.5) / 2, 0.5)
        f = np.array(bsdf.eval(mi.BSDFContext(), si, mi.Vector3f(wi.T.astype(np.float32)))).T
        g = ward_lobe(wi[:, None], wo[:, None], np.array([au]), np.array([av]), np.array([angle]))[:, 0]
        ref = (np.asarray(alb) / np.pi + 0.5 * g[:, None]) * wi[:, 2:3]
        assert np.allclose(f, ref, rtol=2e-3, atol=1e-6)


def test_ward_plugin_sampling_is_consistent(tmp_path, rng):
    """sample() returns eval/pdf, and the pdf integrates to one over the hemisphere."""
    bsdf = _ward_bsdf(tmp_path, 0.3)
    n = 200_000
    si = dr.zeros(mi.SurfaceInteraction3f, n)
    si.wi = mi.Vector3f(0.3, -0.2, 0.93)
    si.wi = dr.normalize(si.wi)
    si.uv = mi.Point2f(0.25, 0.5)
    ctx = mi.BSDFContext()
    s1 = mi.Float(rng.random(n).astype(np.float32))
    s2 = mi.Point2f(rng.random(n).astype(np.float32), rng.random(n).astype(np.float32))
    bs, weight = bsdf.sample(ctx, si, s1, s2)
    value, pdf = bsdf.eval_pdf(ctx, si, bs.wo)
    ok = np.array(bs.pdf) > 0
    w = np.array(weight).T[ok]
    ratio = (np.array(value) / np.maximum(np.array(pdf), 1e-12)).T[ok]
    assert np.allclose(w, ratio, rtol=1e-3, atol=1e-6)
    # ∫ pdf dω by uniform hemisphere sampling
    u = rng.random((n, 2))
    d = mi.warp.square_to_uniform_hemisphere(mi.Point2f(*u.T.astype(np.float32)))
    integral = float(np.mean(np.array(bsdf.pdf(ctx, si, d))) * 2 * np.pi)
    assert abs(integral - 1.0) < 0.03


def test_ward_plugin_updates_its_lobe_mixture_when_colours_change(tmp_path):
    """mi.traverse: setting ks to zero makes the plugin sample its diffuse lobe only
    (the mixture weight follows k_s and albedo, as in tabulated_microfacet)."""
    bsdf = _ward_bsdf(tmp_path, 0.3)
    params = mi.traverse(bsdf)
    params["ks"] = mi.Float(np.zeros(6, np.float32))
    params.update()
    assert np.allclose(np.array(bsdf.spec_weight), [0.0, 1.0])   # texel 2 has no albedo either
