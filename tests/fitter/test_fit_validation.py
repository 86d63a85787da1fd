"""fitter.validation: a texel takes its own lobe only where the lobe predicts the texel's
held-out samples better than its table (docs/fitting.md, "Tabulated or parametric")."""
from __future__ import annotations

import numpy as np

from fitter.partial import PartialNDFFit
from fitter.refit import refit
from fitter.samples import extract_samples
from fitter.validation import sample_folds
from microfacet.analytic import make_ndf
from microfacet.material import FIT_FLAGS
from microfacet.procedural import tabulate_material
from microfacet.reference import test_manifest, write_reference_capture

ALBEDO = np.array([0.3, 0.3, 0.3])


def _fits(folder, kind, noise, lights, lobes):
    """The ground truth, and the fit of its ideal capture with and without the fallback."""
    mat = tabulate_material(kind, 0.15, 0.3, rotation_deg=20.0, eta=1.5, ks=0.3, albedo=ALBEDO, texels=(3, 3))
    write_reference_capture(folder, test_manifest(texels=(3, 3), lights=lights), mat, noise=noise, seed=3)
    s = extract_samples(folder)
    on, off = (PartialNDFFit(lobes=lobes, lobe_fallback=fb).fit(s) for fb in (True, False))
    return mat, s, on, off


def _ndf_error(fit, s, mat):
    """Per-texel relative L2 error of D over the observed bins."""
    n = s.n_texels
    gt = mat.texel_ndfs(s.rows, s.cols).reshape(n, -1)
    rec, obs = fit.tables_.reshape(n, -1), fit.observed_.reshape(n, -1)
    return np.sqrt(((rec - gt) ** 2 * obs).sum(1) / ((gt ** 2) * obs).sum(1))


def test_folds_interleave_the_lights():
    f = sample_folds(10, k=4)
    assert f.tolist() == [0, 1, 2, 3, 0, 1, 2, 3, 0, 1]


def test_samples_of_the_lobes_own_family_take_the_lobe(tmp_path):
    """GGX texels with 2 % noise: the lobe (of their own family) predicts the held-out
    lights as well as the table, so most texels take it (where the table wins one of the
    four folds, it is a tie and the table stays). The choice is made on the samples'
    radiance, not on D, so D may differ a little either way (here: within 15 %)."""
    mat, s, on, off = _fits(tmp_path, "ggx", 0.02, (12, 12), 1)
    assert on.parametric_.mean() >= 0.5
    assert not off.parametric_.any()
    assert not on.joint_.any()            # one camera cannot fix η: no joint fit (fitter.joint_lobe)
    assert _ndf_error(on, s, mat).mean() <= 1.15 * _ndf_error(off, s, mat).mean()
    assert np.all(np.isfinite(on.tables_)) and np.all(on.tables_ >= 0)
    assert np.all((on.ks_ >= 0) & np.isfinite(on.ks_))


def test_clean_samples_of_a_shape_no_lobe_holds_keep_the_table(tmp_path):
    """A two-lobe satin NDF under a one-lobe prior, clean and dense: the table holds what
    the lobe cannot, predicts the held-out lights better, and is kept."""
    mat, s, on, off = _fits(tmp_path, "satin2", 0.0, (20, 20), 1)
    assert on.parametric_.mean() <= 0.25
    err_on = _ndf_error(on, s, mat)
    assert err_on.mean() <= _ndf_error(off, s, mat).mean() * 1.05


def test_the_flag_is_a_documented_bit():
    assert FIT_FLAGS["parametric"] == 64
    assert len(set(FIT_FLAGS.values())) == len(FIT_FLAGS)


def test_no_texel_without_a_fit_switches(tmp_path):
    """Texels that had too few samples keep the documented default (flag no_fit only)."""
    mat = tabulate_material("ggx", 0.2, 0.2, eta=1.5, ks=0.3, albedo=ALBEDO, texels=(2, 2))
    write_reference_capture(tmp_path, test_manifest(texels=(2, 2), lights=(3, 3)), mat, seed=1)
    fit = PartialNDFFit(lobes=1, min_samples=100).fit(extract_samples(tmp_path))
    assert not fit.ok_.any() and not fit.parametric_.any()


def test_with_several_cameras_each_camera_is_a_fold():
    """Held out by camera, the choice asks what users judge a fit by: a view it did not see."""
    camera = np.repeat([0, 1], 6)
    assert sample_folds(12, camera).tolist() == camera.tolist()
    assert sample_folds(12, np.zeros(12, int)).tolist() == sample_folds(12).tolist()


def test_the_choice_rule():
    """A parametric candidate must beat the table on every fold; of those that do, the
    smaller total wins; a split verdict keeps the table."""
    from fitter.validation import JOINT, LOBE, TABLE, choose_model
    table = [[1.0, 1.0, 1.0, 1.0], [1.0, 1.0, 1.0, 1.0]]
    lobe = [[0.5, 0.3, 0.5, 2.0], [0.5, 0.3, 0.5, 0.1]]
    joint = [[0.4, 0.2, 2.0, 2.0], [0.4, 0.95, 0.1, 0.1]]
    # texel 0: both beat the table, joint's total smaller; 1: lobe's smaller;
    # 2: joint loses fold 0, lobe beats it on both; 3: neither beats it on every fold
    got = choose_model([table, lobe, joint]).tolist()
    assert got == [JOINT, LOBE, LOBE, TABLE]


def _two_view_samples(folder, mat, lights):
    """Ideal samples of ``mat`` from the 45° camera and a steep one (15° from the normal),
    joined with their cameras (fitter.samples.join_samples)."""
    from fitter.samples import join_samples
    parts = []
    for k, theta in enumerate((45.0, 15.0)):
        write_reference_capture(folder / f"c{k}", test_manifest(texels=(3, 3), lights=lights,
                                                                camera_theta_deg=theta), mat, seed=k)
        parts.append(extract_samples(folder / f"c{k}"))
    return join_samples(parts)


def test_two_views_of_a_ggx_texel_take_its_joint_fit(tmp_path):
    """Two views of an anisotropic GGX with η = 1.6: the joint fit (fitter.joint_lobe) is
    the model itself and predicts both views better than the table and the shape prior,
    whose η comes from the per-texel rule; the texels that take it take its η, k_s and
    a_d, within a few per cent of the truth, and are flagged."""
    mat = tabulate_material("ggx", 0.2, 0.35, rotation_deg=30.0, eta=1.6, ks=0.4, albedo=ALBEDO, texels=(3, 3))
    s = _two_view_samples(tmp_path, mat, (12, 12))
    fit = PartialNDFFit(lobes=1).fit(s)
    j = fit.joint_
    assert j.sum() >= 5 and np.all(fit.parametric_[j])
    assert np.allclose(fit.eta_[j], 1.6, rtol=0.05)
    assert np.allclose(fit.ks_[j], 0.4, rtol=0.05)
    assert np.allclose(fit.albedo_[j], ALBEDO, atol=0.02)
    n = s.n_texels
    assert np.allclose(fit.tables_.reshape(n, -1) @ fit.grid.normalisation_weights, 1.0, rtol=1e-4)
    fixed = PartialNDFFit(lobes=1, eta=1.5).fit(s)          # a fixed η alone: no joint candidate
    assert not fixed.joint_.any() and not fixed.eta_determined_.any()
    assert FIT_FLAGS["joint_lobe"] == 128


def test_at_a_held_eta_the_joint_fit_is_a_candidate_only_for_the_texels_given(tmp_path):
    """The pipeline's refit holds the material's pooled η and offers the joint fit, at
    that η, to the texels whose own joint fit determined η (``joint_texels``). At the true
    η the joint fit is the model: the texels given take it with η exactly the held one
    and k_s within a few per cent; the others cannot take it. At a held η of 3 (a Fresnel
    rise the data do not have) the texels that take it keep that η, not one of their own."""
    mat = tabulate_material("ggx", 0.2, 0.35, rotation_deg=30.0, eta=1.6, ks=0.4, albedo=ALBEDO, texels=(3, 3))
    s = _two_view_samples(tmp_path, mat, (12, 12))
    given = np.zeros(s.n_texels, bool)
    given[:5] = True
    fit = PartialNDFFit(lobes=1, eta=1.6, joint_texels=given).fit(s)
    assert np.array_equal(fit.eta_determined_, given)
    assert fit.joint_[given].sum() >= 3 and not fit.joint_[~given].any()
    assert np.allclose(fit.eta_, 1.6) and np.allclose(fit.ks_[fit.joint_], 0.4, rtol=0.05)
    off = PartialNDFFit(lobes=1, eta=3.0, joint_texels=np.ones(s.n_texels, bool)).fit(s)
    assert np.allclose(off.eta_, 3.0)


def test_at_a_held_eta_a_texel_not_given_fits_as_if_its_chunk_mates_were_not(tmp_path):
    """At a held η the joint fit runs for the chunk as soon as one texel is given; a texel
    not given still starts from its own free GGX fit, so its result is the same whether
    its chunk-mates are given or not. (The stopping test is a mean over the chunk, so the
    rounds are fixed here: ``tol`` 0.)"""
    mat = tabulate_material("ggx", 0.2, 0.35, rotation_deg=30.0, eta=1.6, ks=0.4, albedo=ALBEDO, texels=(3, 3))
    s = _two_view_samples(tmp_path, mat, (12, 12))
    given = np.zeros(s.n_texels, bool)
    given[:4] = True
    with_mates, alone = (PartialNDFFit(lobes=1, eta=2.0, joint_texels=g, tol=0.0, max_iter=6).fit(s)
                         for g in (given, np.zeros(s.n_texels, bool)))
    rest = ~given
    for name in ("tables_", "ks_", "albedo_", "eta_"):
        np.testing.assert_array_equal(getattr(with_mates, name)[rest], getattr(alone, name)[rest], err_msg=name)


def test_a_texel_that_takes_its_joint_fit_in_the_refit_takes_it_whole(tmp_path):
    """The joint fit is a model of the whole NDF: in a refit, a texel that takes it keeps
    its GGX in every bin, not the completed table's unobserved bins spliced on, so two
    refits from very different completions give those texels the same tables and k_s."""
    mat = tabulate_material("ggx", 0.2, 0.35, rotation_deg=30.0, eta=1.6, ks=0.4, albedo=ALBEDO, texels=(3, 3))
    s = _two_view_samples(tmp_path, mat, (12, 12))
    g = PartialNDFFit().grid
    n = s.n_texels
    fits = [refit(s, np.broadcast_to(g.tabulate(make_ndf("ggx", a)), (n, *g.shape)), lobes=1) for a in (0.05, 0.8)]
    both = fits[0].joint_ & fits[1].joint_
    assert both.sum() >= 3
    np.testing.assert_allclose(fits[0].tables_[both], fits[1].tables_[both], rtol=1e-6, atol=1e-9)
    np.testing.assert_allclose(fits[0].ks_[both], fits[1].ks_[both], rtol=1e-6)
    unobserved = ~fits[0].observed_[both]
    assert unobserved.any() and (fits[0].tables_[both][unobserved] > 0).mean() > 0.9


def test_two_views_give_the_table_the_measured_eta(tmp_path, monkeypatch):
    """With two cameras and a free η, the table is fitted at the joint fit's η where the data
    determine it (fitter.joint_lobe.measured_eta), not at the per-texel rule's. On a
    Beckmann NDF (outside the shape prior's GGX family) the rule drifts to the largest η its
    flat misfit allows (about 2.1 here); the measured η is within 12 % of the truth, 1.6."""
    mat = tabulate_material("beckmann", 0.2, 0.35, rotation_deg=30.0, eta=1.6, ks=0.4, albedo=ALBEDO,
                            texels=(3, 3))
    s = _two_view_samples(tmp_path, mat, (12, 12))
    import fitter.partial as partial
    searched = []

    def search_eta(misfit, cos_d, *args, **kw):          # the rule, on the texels it is asked for
        searched.append(cos_d.shape[1])
        return real_search(misfit, cos_d, *args, **kw)
    real_search = partial.search_eta
    monkeypatch.setattr(partial, "search_eta", search_eta)
    fit = PartialNDFFit(lobes=1, lobe_fallback=False).fit(s)
    assert not fit.parametric_.any()
    assert np.allclose(fit.eta_, 1.6, rtol=0.12)
    assert searched == []                                  # every η measured: no search at all
