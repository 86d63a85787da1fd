"""fitter.partial: round trips from known ground truth through ideal captures
(microfacet.reference), docs/method.md §5. Issue 4's must-show tests 1-4."""
from __future__ import annotations

import shutil

import numpy as np
import pytest

from fitter.diffuse import masked_quantile
from fitter.eta_search import conservative_eta
from fitter.prior import noise_misfit
from fitter.partial import PartialNDFFit
from fitter.refit import refit
from fitter.samples import extract_samples, reference_samples
from fitter.splat import Splat, fill_on_disk, push_pull
from microfacet.analytic import make_ndf
from microfacet.capture import Manifest
from microfacet.errors import FormatError
from microfacet.exr import read_channel, write_exr
from microfacet.grid import DEFAULT_GRID
from microfacet.procedural import tabulate_material
from microfacet.reference import test_manifest, write_reference_capture

ALBEDO = np.array([0.4, 0.3, 0.2])
KS, ETA = 0.2, 1.5


def _material(kind, au, av, texels, pattern="uniform", rotation=30.0):
    return tabulate_material(kind, au, av, rotation_deg=rotation, eta=ETA, ks=KS, albedo=ALBEDO,
                             texels=texels, pattern=pattern)


def _errors(fit, samples, mat):
    """Per-texel relative L2 error of D on observed bins and relative errors of k_s,
    albedo and the absolute error of η."""
    n = samples.n_texels
    gt = mat.texel_ndfs(samples.rows, samples.cols).reshape(n, -1)
    rec = fit.tables_.reshape(n, -1)
    obs = fit.observed_.reshape(n, -1)
    d = np.sqrt(((rec - gt) ** 2 * obs).sum(1) / ((gt ** 2) * obs).sum(1))
    return dict(ndf=d, ks=np.abs(fit.ks_ / KS - 1).max(1), eta=np.abs(fit.eta_ - ETA),
                albedo=np.abs(fit.albedo_ / ALBEDO - 1).max(1), coverage=obs.mean(1))


def _capture(folder, mat, texels, lights=(20, 20), noise=0.0, seed=0, saturation=float("inf")):
    m = test_manifest(texels=texels, lights=lights, saturation=saturation)
    write_reference_capture(folder, m, mat, noise=noise, seed=seed)
    return folder


@pytest.fixture(scope="module")
def ggx_capture(tmp_path_factory):
    mat = _material("ggx", 0.1, 0.25, (8, 8), pattern="concentric")
    return _capture(tmp_path_factory.mktemp("ggx"), mat, (8, 8)), mat


@pytest.fixture(scope="module")
def ggx_fit(ggx_capture):
    folder, mat = ggx_capture
    s = extract_samples(folder)
    return PartialNDFFit().fit(s), s, mat


# -- 1. round trips on observed bins ---------------------------------------------------------
def test_anisotropic_ggx_round_trip(ggx_fit):
    """Noise-free, α = (0.1, 0.25), a concentric rotation field: every texel's NDF on its
    observed bins within 5 % relative L2; albedo 2 %, k_s 3 %, η 0.05."""
    fit, s, mat = ggx_fit
    e = _errors(fit, s, mat)
    print(f"\nGGX: D err max {e['ndf'].max():.4f}, k_s {e['ks'].max():.4f}, "
          f"η {e['eta'].max():.4f}, albedo {e['albedo'].max():.4f}, coverage {e['coverage'].mean():.2f}")
    assert fit.ok_.all()
    assert 0.3 < e["coverage"].min() and e["coverage"].max() < 0.95   # a partial NDF
    assert e["ndf"].max() < 0.05
    assert e["albedo"].max() < 0.02
    assert e["ks"].max() < 0.03
    assert e["eta"].max() < 0.05


def test_satin_two_lobe_round_trip(tmp_path):
    """The two-lobe satin NDF (analytic.satin2), fitted with the two-lobe prior."""
    mat = _material("satin2", 0.15, 0.3, (6, 6), rotation=30.0)
    s = extract_samples(_capture(tmp_path / "cap", mat, (6, 6)))
    fit = PartialNDFFit(lobes=2).fit(s)
    e = _errors(fit, s, mat)
    print(f"\nsatin2: D err max {e['ndf'].max():.4f}, k_s {e['ks'].max():.4f}, "
          f"η {e['eta'].max():.4f}, albedo {e['albedo'].max():.4f}")
    assert e["ndf"].max() < 0.05
    assert e["albedo"].max() < 0.02
    assert e["ks"].max() < 0.03
    assert e["eta"].max() < 0.05


def test_unobserved_bins_hold_the_documented_fallback(ggx_fit):
    """Outside the observed region the table is the fitted lobe, not zero: positive,
    normalised, and for a GGX ground truth close to it there too."""
    fit, s, mat = ggx_fit
    t = fit.tables_.reshape(s.n_texels, -1).astype(np.float64)
    assert np.all(t >= 0) and np.all(np.isfinite(t))
    np.testing.assert_allclose(t @ DEFAULT_GRID.normalisation_weights, 1.0, rtol=1e-5)
    gt = mat.texel_ndfs(s.rows, s.cols).reshape(s.n_texels, -1)
    un = ~fit.observed_.reshape(s.n_texels, -1)
    err = np.sqrt(((t - gt) ** 2 * un).sum(1) / ((gt ** 2) * un).sum(1))
    assert err.max() < 0.1


def test_broad_lobe_keeps_its_eta(tmp_path):
    """A broad GGX lobe (α = 0.7, like measured paper): the single-lobe prior may be as
    wide as the data, so η is recovered rather than pushed to its floor (with the prior
    capped at α = 0.5, η sat at 1.2 and the misfit was 10× larger)."""
    mat = _material("ggx", 0.7, 0.7, (3, 3), rotation=0.0)
    s = extract_samples(_capture(tmp_path / "broad", mat, (3, 3)))
    fit = PartialNDFFit(lobes="auto").fit(s)
    e = _errors(fit, s, mat)
    print(f"\nbroad GGX: η {fit.eta_.round(3)}, D err max {e['ndf'].max():.4f}, k_s {e['ks'].max():.4f}, "
          f"albedo {e['albedo'].max():.4f}")
    assert np.all(fit.lobe_count_ == 1)
    assert e["eta"].max() < 0.1
    # a_d and a broad lobe trade off along a flat valley of the misfit; the texels hold
    # the GGX fit's a_d (BROAD_LOBE). Left to the fixed point of a_d: k_s 9 %, D 2.5 %.
    assert e["ndf"].max() < 0.02 and e["ks"].max() < 0.03 and e["albedo"].max() < 0.02


def test_only_broad_lobes_that_fit_hold_the_ggx_albedo():
    """hold_broad: a single lobe wider than BROAD_LOBE holds the GGX albedo only where
    it explains the data; a narrow lobe, a badly fitting broad one (one lobe stretched
    over a satin's two), a two-lobe texel or one without a GGX fit keep their own."""
    from fitter.diffuse import BROAD_LOBE_MISFIT, hold_broad
    from fitter.prior import LobeFit, lobe_width

    def lobe(alpha):        # an isotropic GGX lobe of width alpha, peak 1 at the pole
        return [1.0, 0.0, 0.0, 1.0 / alpha ** 2, 1.0 / alpha ** 2, 0.0]

    beta = np.array([[lobe(a)] for a in (0.7, 0.2, 0.7, 0.7, 0.7)])
    np.testing.assert_allclose(lobe_width(beta[:, 0]), [0.7, 0.2, 0.7, 0.7, 0.7])
    fit = LobeFit(beta, np.array([0.003, 0.003, 10 * BROAD_LOBE_MISFIT, 0.003, 0.003]))
    ggx = np.full((5, 3), 0.2)
    ggx[4] = np.nan
    single = np.array([True, True, True, False, True])
    hold, d = hold_broad(fit, single, np.full((5, 3), 0.1), ggx)
    assert hold.tolist() == [True, False, False, False, False]
    np.testing.assert_allclose(d[:, 0], [0.2, 0.1, 0.1, 0.1, 0.1])


def test_auto_lobes_choose_what_the_data_support(tmp_path):
    """``lobes="auto"``: one lobe for a GGX texel, two for a satin texel whose two
    thread lobes both lie in the observed patch, and the same fit as the fixed choice."""
    ggx = _material("ggx", 0.1, 0.25, (2, 2), rotation=30.0)
    satin = _material("satin2", 0.15, 0.3, (2, 2), rotation=30.0)
    for mat, want in ((ggx, 1), (satin, 2)):
        s = extract_samples(_capture(tmp_path / f"c{want}", mat, (2, 2)))
        auto = PartialNDFFit(lobes="auto").fit(s)
        fixed = PartialNDFFit(lobes=want).fit(s)
        assert np.all(auto.lobe_count_ == want)
        # the same fit, reached on a different path (round 0 fits both priors)
        assert np.abs(auto.eta_ - fixed.eta_).max() < 0.02
        d = np.linalg.norm(auto.tables_ - fixed.tables_, axis=(1, 2)) / np.linalg.norm(fixed.tables_, axis=(1, 2))
        assert d.max() < 0.02
    with pytest.raises(ValueError, match="lobes"):
        PartialNDFFit(lobes="two").fit(s)


def test_conservative_eta_rule():
    """The largest η within the tolerance of the best misfit, measured above the noise
    floor; with no tolerance, the parabola through the minimum."""
    t = np.linspace(-1.0, 1.0, 21)[:, None].repeat(3, 1)
    res = np.stack([0.01 + 0.05 * np.abs(t[:, 0] - 0.2),             # a sharp minimum at 0.2
                    0.01 + 0.001 * np.abs(t[:, 1]),                  # flat: all within 10 %
                    0.01 + 0.05 * np.abs(t[:, 2] - 0.2)], 1)
    best = conservative_eta(t, res, 0.0)
    np.testing.assert_allclose(best, [0.2, 0.0, 0.2], atol=1e-9)
    tol = conservative_eta(t, res, 0.1, floor=np.array([0.0, 0.0, 0.01]))
    assert abs(tol[0] - 0.22) < 1e-9                         # where the misfit reaches 0.011
    assert tol[1] == 1.0                                     # the whole range fits
    assert abs(tol[2] - 0.2) < 1e-9                          # all of the misfit is noise


def test_noise_misfit_measures_sample_noise():
    """Half the mean square difference of consecutive relative residuals: σ² for
    independent relative noise σ, whatever the smooth misfit of the prior."""
    rng = np.random.default_rng(3)
    q = np.linspace(0, 1, 4000)[:, None]
    e_fit = np.exp(-((q - 0.5) ** 2) / 0.1) * np.ones((1, 2))
    smooth = 1.0 + 0.2 * np.sin(6 * q)                                  # prior misfit
    e = e_fit * smooth * (1.0 + np.array([0.0, 0.05]) * rng.standard_normal((4000, 2)))
    nu = noise_misfit(e, e_fit, np.ones_like(e))
    assert nu[0] < 1e-5
    assert abs(nu[1] / 0.05 ** 2 - 1) < 0.15


# -- 2. convergence and independence of the starting guess ----------------------------------
def test_iteration_converges_to_one_fixed_point():
    m = test_manifest(texels=(2, 2), lights=(20, 20))
    mat = _material("ggx", 0.12, 0.3, (2, 2), rotation=40.0)
    s = reference_samples(m, mat)
    g = DEFAULT_GRID
    starts = [None, g.tabulate(make_ndf("ggx", 0.05)), g.tabulate(make_ndf("ggx", 0.6)),
              g.tabulate(make_ndf("beckmann", 0.2, 0.5))]
    fits = [PartialNDFFit(init=init, tol=1e-5).fit(s) for init in starts]
    for f in fits:
        for phase in f.phase_histories_[0]:
            # each round's change falls steadily (geometrically), down to the tolerance
            assert np.all(np.diff(phase) < 0), phase
            assert phase[-1] < 1e-4
        assert len(f.phase_histories_[0][0]) >= 3
    ref = fits[0]
    for f in fits[1:]:
        d = np.linalg.norm(f.tables_ - ref.tables_, axis=(1, 2)) / np.linalg.norm(ref.tables_, axis=(1, 2))
        assert d.max() < 1e-3
        assert np.abs(f.eta_ - ref.eta_).max() < 1e-3
        assert np.abs(f.ks_ / ref.ks_ - 1).max() < 1e-3
        assert np.abs(f.albedo_ - ref.albedo_).max() < 1e-4


# -- 3. sensor noise ---------------------------------------------------------------------
def test_errors_grow_gracefully_with_noise(tmp_path):
    mat = _material("ggx", 0.15, 0.3, (4, 4))
    levels = [0.0, 0.01, 0.03, 0.1]
    rows = []
    for k, noise in enumerate(levels):
        s = extract_samples(_capture(tmp_path / f"n{k}", mat, (4, 4), noise=noise, seed=k))
        e = _errors(PartialNDFFit().fit(s), s, mat)
        rows.append([noise, np.median(e["ndf"]), np.median(e["ks"]), np.median(e["eta"]),
                     np.median(e["albedo"])])
    print("\nnoise (rel. σ per pixel) | D rel L2 | k_s rel | η abs | albedo rel   (medians, 16 texels)")
    for r in rows:
        print(f"{r[0]:>24.3f} | {r[1]:8.4f} | {r[2]:7.4f} | {r[3]:5.3f} | {r[4]:.4f}")
    rows = np.array(rows)
    assert rows[0, 1] < 0.05 and rows[0, 3] < 0.05
    assert np.all(np.diff(rows[:, 1]) > 0)             # D error grows with the noise ...
    low = rows[1:3]                                    # ... and, up to 3 % noise, gracefully:
    assert np.all(low[:, 1] < 0.01 + 1.5 * low[:, 0])  # D error ≈ noise level
    assert np.all(low[:, 2] < 0.01 + 1.0 * low[:, 0])  # k_s
    assert np.all(low[:, 3] < 0.05)                    # η
    assert np.all(low[:, 4] < 0.005 + 0.5 * low[:, 0]) # albedo
    # At 10 % noise per pixel the fit degrades (η is weakly determined by one view, and
    # k_s follows it) but stays bounded: no blow-up, no NaN.
    assert rows[-1, 1] < 0.3 and rows[-1, 4] < 0.1 and np.all(np.isfinite(rows))


# -- 4. damaged captures -------------------------------------------------------------------
def test_damaged_capture_is_excluded_and_reported_not_silently_wrong(ggx_capture, tmp_path):
    folder = tmp_path / "cap"
    shutil.copytree(ggx_capture[0], folder)
    mat = ggx_capture[1]
    m = Manifest.load(folder)
    rng = np.random.default_rng(5)
    lost = rng.choice(len(m.images), 40, replace=False)
    for k in lost[:20]:
        (folder / m.images[k].file).unlink()                    # missing
    for k in lost[20:30]:
        (folder / m.images[k].file).write_bytes(b"\x76\x2f\x31\x01garbage")   # corrupt
    for k in lost[30:]:                                          # NaN images
        img = read_channel(folder / m.images[k].file, "RGB")
        write_exr(folder / m.images[k].file, {"RGB": np.full_like(img, np.nan)})
    s = extract_samples(folder)
    assert len(s.exclusions["missing"]) == 20 and len(s.exclusions["corrupt"]) == 10
    assert len(s.exclusions["nonfinite"]) == 10
    assert not s.valid[lost].any()
    e = _errors(PartialNDFFit().fit(s), s, mat)
    assert e["ndf"].max() < 0.05 and e["eta"].max() < 0.05 and e["albedo"].max() < 0.02


def test_saturated_peak_is_not_fitted_from_clipped_pixels(ggx_capture, ggx_fit, tmp_path):
    """Saturated pixels are dropped: the fit on what remains is still right, and bins
    that only clipped pixels saw are not claimed as measured."""
    folder, mat = ggx_capture
    m = Manifest.load(folder)
    imgs = np.stack([read_channel(folder / im.file, "RGB") for im in m.images])
    sat = float(np.percentile(imgs[imgs > 0], 99.5))        # clips the brightest highlights
    s = extract_samples(_capture(tmp_path / "sat", mat, (8, 8), saturation=sat))
    n_sat = sum(s.exclusions["saturated"].values())
    assert n_sat > 0 and (~s.valid).sum() == n_sat
    fit = PartialNDFFit().fit(s)
    e = _errors(fit, s, mat)
    assert e["ndf"].max() < 0.05 and e["albedo"].max() < 0.02
    clean = ggx_fit[0]
    assert fit.sampled_.sum() < clean.sampled_.sum()           # fewer bins hold samples
    assert not np.any(fit.sampled_ & ~clean.sampled_)


def test_no_usable_images_is_a_clear_error(ggx_capture, tmp_path):
    folder = tmp_path / "cap"
    shutil.copytree(ggx_capture[0], folder)
    for im in Manifest.load(folder).images:
        (folder / im.file).write_bytes(b"")
    with pytest.raises(FormatError, match="unusable capture images"):
        extract_samples(folder)


def test_texels_without_samples_are_flagged():
    m = test_manifest(texels=(2, 2), lights=(6, 6))
    s = reference_samples(m, _material("ggx", 0.2, 0.2, (2, 2)))
    s.valid[:, 1] = False
    fit = PartialNDFFit(min_samples=16).fit(s)
    assert fit.ok_.tolist() == [True, False, True, True]
    assert not fit.observed_[1].any() and np.all(fit.ks_[1] == 0)


# -- refit after synthesis (docs/method.md §5.5) --------------------------------------------------
def test_refit_with_completed_tables_keeps_the_fit(ggx_fit):
    fit, s, mat = ggx_fit
    completed = mat.texel_ndfs(s.rows, s.cols).reshape(s.n_texels, *DEFAULT_GRID.shape)
    r = refit(s, completed)
    e = _errors(r, s, mat)
    assert e["ndf"].max() < 0.05 and e["ks"].max() < 0.03 and e["eta"].max() < 0.05
    un = ~r.observed_
    # unobserved bins come from the completed tables (up to normalisation)
    ratio = r.tables_[un] / np.maximum(completed[un], 1e-12)
    assert np.median(np.abs(ratio - 1)) < 0.02


def test_refit_keeps_the_a_d_the_partial_fit_held(tmp_path):
    """The pipeline's refit holds each texel's η and, where the partial fit held a_d at
    the GGX albedo (a broad lobe, ``albedo_held_``), that a_d (``held_albedo``): a refit
    of one round would not hold it again, and left to the fixed point a broad lobe's a_d
    drifts (k_s 9 % off, test_broad_lobe_keeps_its_eta). On a broad GGX (α = 0.7) the
    refit keeps that a_d exactly and still recovers k_s and D."""
    broad = _material("ggx", 0.7, 0.7, (3, 3), rotation=0.0)
    s = extract_samples(_capture(tmp_path / "broad", broad, (3, 3)))
    fit = PartialNDFFit(lobes="auto").fit(s)
    assert fit.albedo_held_.all()
    completed = broad.texel_ndfs(s.rows, s.cols).reshape(s.n_texels, *DEFAULT_GRID.shape)
    held = np.where(fit.albedo_held_[:, None], fit.albedo_, np.nan)
    r = refit(s, completed, lobes="auto", eta=fit.eta_, held_albedo=held)
    np.testing.assert_array_equal(r.albedo_, fit.albedo_)
    np.testing.assert_array_equal(r.eta_, fit.eta_)
    assert r.albedo_held_.all()
    e = _errors(r, s, broad)
    assert e["ndf"].max() < 0.02 and e["ks"].max() < 0.03 and e["albedo"].max() < 0.02
    free = refit(s, completed, lobes="auto", eta=fit.eta_)            # one round, nothing held
    assert not free.albedo_held_.any() and np.abs(free.albedo_ - fit.albedo_).max() > 1e-4
    other = np.full_like(held, 0.25)                  # held through η rounds too, not replaced
    np.testing.assert_array_equal(PartialNDFFit(lobes="auto", held_albedo=other).fit(s).albedo_, other)
    with pytest.raises(ValueError, match="held_albedo must be in"):
        PartialNDFFit(held_albedo=np.full((s.n_texels, 3), 1.5)).fit(s)


# -- building blocks -------------------------------------------------------------------------
def test_push_pull_keeps_known_values_and_fills_holes():
    rng = np.random.default_rng(0)
    t, p = np.meshgrid(np.linspace(0, 1, 32), np.linspace(0, 2 * np.pi, 96, endpoint=False),
                       indexing="ij")
    truth = (1 + t + 0.3 * np.cos(p))[None]
    w = (rng.random((1, 32, 96)) < 0.3).astype(float)
    out = push_pull(truth * w, w)
    np.testing.assert_allclose(out[w > 0], truth[w > 0], rtol=1e-6)
    err = np.abs(out / truth - 1)
    assert err.max() < 0.12 and err.mean() < 0.01     # bilinear pull (block-constant: 0.016)


def test_fill_on_disk_takes_gaps_near_the_pole_from_their_angular_neighbours():
    """Samples on tracks of constant h_y (as a row of LEDs gives) with a gap between two
    tracks that crosses the pole; the value is 1 within 15° of the pole and 3 beyond.
    Bins in the gap near the pole must get ≈ 1 from the tracks beside them, although in
    (ring, φ) index space they neighbour the far bins."""
    g = DEFAULT_GRID
    hx, hy = np.meshgrid(np.linspace(-0.6, 0.6, 121), np.r_[np.arange(-0.6, -0.03, 0.03), np.arange(0.06, 0.6, 0.03)])
    h = np.stack([hx.ravel(), hy.ravel(), np.sqrt(1 - hx.ravel() ** 2 - hy.ravel() ** 2)], -1)[:, None]
    value = np.where(h[..., 2] > np.cos(np.radians(15)), 1.0, 3.0)
    filled = fill_on_disk(g, Splat.on_disk(h.transpose(1, 0, 2), 64), value, np.ones(value.shape))[0]
    c = g.centre_directions.reshape(-1, 3)
    gap = (np.abs(c[:, 1]) < 0.03) & (c[:, 2] > np.cos(np.radians(10)))
    assert gap.sum() > 50
    assert np.abs(filled[gap] - 1.0).max() < 0.05


def test_masked_quantile_matches_numpy():
    rng = np.random.default_rng(1)
    for trial in range(30):                       # ties (rounded), sparse masks, q at the ends
        a = rng.normal(size=(50, 7))
        a = np.round(a, 1) if trial % 2 else a
        mask = rng.random((50, 7)) < rng.uniform(0.05, 1.0)
        mask[:, 0] = False                        # a column with no sample: NaN
        for q in (0.0, 0.3, 0.5, 1.0):
            got = masked_quantile(a, mask, q)
            want = [np.quantile(a[mask[:, j], j], q) if mask[:, j].any() else np.nan for j in range(7)]
            np.testing.assert_allclose(got, want, rtol=1e-12)
