"""fitter.anchors: the partial fit's rounds at anchor texels, one round from them
elsewhere (docs/fitting.md, "Anchor texels"), against the full fit and the truth."""
from __future__ import annotations

import numpy as np
import pytest

from fitter.anchors import anchor_texels
from fitter.partial import PartialNDFFit
from fitter.pipeline import fit_capture
from fitter.samples import reference_samples
from microfacet.analytic import make_ndf
from microfacet.grid import DEFAULT_GRID as GRID
from microfacet.material import Material
from microfacet.procedural import tabulate_material
from microfacet.reference import test_manifest

SIZE = 16


def _mosaic(patch: int):
    """A paper-like broad GGX (η 1.3) and a glossy anisotropic one (η 2.2) in squares of
    ``patch`` texels at random, each at its own angle, under an albedo texture that varies
    from texel to texel; patch ≥ SIZE: the glossy one everywhere, turning smoothly."""
    rng = np.random.default_rng(3)
    tables = np.stack([GRID.tabulate(make_ndf("ggx", 0.6, 0.6)), GRID.tabulate(make_ndf("ggx", 0.1, 0.3))])
    cells = -(-SIZE // patch)
    kind = np.kron(rng.integers(0, 2, (cells, cells)), np.ones((patch, patch), int))[:SIZE, :SIZE]
    if patch >= SIZE:
        kind[:] = 1
    y, x = np.mgrid[:SIZE, :SIZE]
    rotation = np.where(kind == 1, 0.05 * (x + y), 0.0)
    ks = np.where(kind[..., None] == 1, 0.3, 0.05) * np.array([1.0, 0.9, 0.8])
    mat = Material(grid=GRID, ndf=tables, ndf_index=kind, rotation=rotation, ks=ks.astype(np.float32),
                   eta=np.where(kind == 1, 2.2, 1.3), albedo=rng.uniform(0.1, 0.6, (SIZE, SIZE, 3)).astype(np.float32),
                   provenance={"source": "test mosaic"})
    return mat, reference_samples(test_manifest(texels=(SIZE, SIZE), lights=(20, 20), image_size=(32, 32)), mat)


def _errors(fit, mat):
    """Per texel: |a_d − truth| (mean over RGB), |k_s − truth| / truth, |log η/η_true|."""
    n = SIZE * SIZE
    return (np.abs(fit.albedo_ - mat.albedo.reshape(n, 3)).mean(1),
            np.abs(fit.ks_ / mat.ks.reshape(n, 3) - 1).mean(1),
            np.abs(np.log(fit.eta_ / mat.eta.ravel())))


def _fits(patch):
    mat, s = _mosaic(patch)
    full = PartialNDFFit(lobes="auto").fit(s)
    anchored = PartialNDFFit(lobes="auto", anchor_stride=4).fit(s)
    return mat, full, anchored


def test_anchors_are_the_grid_and_followers_take_their_cell():
    rows, cols = np.divmod(np.arange(5 * 9), 9)
    a, f, near = anchor_texels(rows, cols, 4)
    assert set(zip(rows[a], cols[a])) == {(r, c) for r in (0, 4) for c in (0, 4, 8)}
    assert np.array_equal(np.sort(np.concatenate([a, f])), np.arange(45))
    assert np.array_equal(rows[a][near], rows[f] // 4 * 4)
    assert np.array_equal(cols[a][near], cols[f] // 4 * 4)
    # a chunk of rows none of which is an anchor row: the nearest anchor row is not in it,
    # so every texel is fitted in full
    a, f, _ = anchor_texels(rows[9:27], cols[9:27], 4)
    assert a.size == 18 and f.size == 0


@pytest.fixture(scope="module")
def smooth():
    return _fits(SIZE)


def test_followers_of_one_material_fit_as_the_full_fit(smooth):
    mat, full, anchored = smooth
    followers = ~anchor_mask()
    assert anchored.followed_[followers].mean() > 0.9
    assert not anchored.followed_[~followers].any()
    # a follower takes its anchor's η, so its error is its anchor's (η and k_s, which
    # trades with F̂, a few per cent here), not its own
    for e_full, e_anchored in zip(_errors(full, mat), _errors(anchored, mat)):
        assert np.median(e_anchored) <= 1.5 * np.median(e_full) + 0.01
        assert np.quantile(e_anchored, 0.95) <= 1.5 * np.quantile(e_full, 0.95) + 0.02
    d = np.linalg.norm((anchored.tables_ - full.tables_).reshape(SIZE * SIZE, -1), axis=1)
    assert np.median(d / np.linalg.norm(full.tables_.reshape(SIZE * SIZE, -1), axis=1)) < 1e-2


def test_texels_unlike_their_anchor_are_fitted_in_full():
    """A mosaic finer than the anchors' grid: followers of the other material do not keep
    their anchor's η and a_d (the guard of FOLLOW_MISFIT), so the errors stay the full fit's."""
    mat, full, anchored = _fits(2)
    kind = mat.ndf_index.ravel()
    rows, cols = np.divmod(np.arange(SIZE * SIZE), SIZE)
    alien = kind != kind[(rows // 4 * 4) * SIZE + cols // 4 * 4]
    assert alien.sum() > 30
    assert anchored.followed_[alien].mean() < 0.2
    assert anchored.followed_[~alien & ~anchor_mask()].mean() > 0.6
    for e_full, e_anchored in zip(_errors(full, mat), _errors(anchored, mat)):
        assert np.quantile(e_anchored, 0.9) <= 1.5 * np.quantile(e_full, 0.9) + 0.01


def anchor_mask():
    rows, cols = np.divmod(np.arange(SIZE * SIZE), SIZE)
    return (rows % 4 == 0) & (cols % 4 == 0)


def test_an_anchor_whose_eta_ran_to_the_end_of_its_range_leads_only_a_pooled_fit(monkeypatch):
    """Where each texel keeps its own η, an anchor at an end of the η range (flag
    eta_at_bound, here every one) leads no follower: they are all fitted in full; where η
    is pooled afterwards (``anchor_pooled_eta``) its η is a sample of the material's, and
    it leads."""
    import fitter.anchors as anchors
    mat, s = _mosaic(SIZE)
    monkeypatch.setattr(anchors, "eta_at_bound", lambda eta: np.ones(len(eta), bool))
    own = PartialNDFFit(lobes="auto", anchor_stride=4).fit(s)
    pooled = PartialNDFFit(lobes="auto", anchor_stride=4, anchor_pooled_eta=True).fit(s)
    assert not own.followed_.any() and own.ok_.all()
    assert pooled.followed_[~anchor_mask()].mean() > 0.9
    for e in _errors(own, mat):
        assert np.median(e) < 0.05


@pytest.mark.parametrize("stride", [0, -2, 2.0, "4"])
def test_a_bad_stride_is_refused_by_the_fit_and_before_the_capture_is_read(stride, tmp_path):
    """``anchor_stride`` must be a positive integer: PartialNDFFit refuses it in ``fit``,
    and fit_capture before it opens the capture (here a folder that does not exist)."""
    s = reference_samples(test_manifest(texels=(2, 2), lights=(3, 3)), tabulate_material(
        "ggx", 0.3, 0.3, rotation_deg=0.0, eta=1.5, ks=0.2, albedo=(0.4, 0.3, 0.2), texels=(2, 2)))
    with pytest.raises(ValueError, match="anchor_stride must be a positive integer"):
        PartialNDFFit(anchor_stride=stride).fit(s)
    with pytest.raises(ValueError, match="anchor_stride must be a positive integer"):
        fit_capture(tmp_path / "no capture", tmp_path / "m", anchor_stride=stride, progress=False)
