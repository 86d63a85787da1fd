"""Example-based microfacet synthesis (docs/method.md §6, issue 5).

Ground truth: tabulated materials whose texels are rotated copies of a few NDFs
(concentric brushed metal; a warp/weft satin checker), observed with the fitter's
reference single-view geometry (microfacet.reference.test_manifest on a 4 cm sample),
with 1% multiplicative noise and an unknown per-texel scale in [0.5, 2].
"""
from __future__ import annotations

import numpy as np
import pytest

from fitter.dictionary import dictionary_error, to_dictionary
from fitter.fallback import fallback_fill, reachable_rings
from fitter.synthesis import SynthesisResult, synthesize
from fitter.synthesis_match import (ExampleSpectra, TargetSpectra, correlations_all,
                                    refine_rotation, shape_features)
from synthesis_testdata import default_manifest, partial_capture, relative_l2
from microfacet.analytic import make_ndf
from microfacet.grid import NDFGrid
from microfacet.material import Material
from microfacet.procedural import tabulate_material

GRID = NDFGrid()
COARSE = NDFGrid(16, 48)
BRUSHED = dict(ndf="ggx", alpha_u=0.08, alpha_v=0.35, pattern="concentric")
SATIN = dict(ndf="satin2", alpha_u=0.1, alpha_v=0.3, pattern="checker")


def capture(kind, texels, grid=GRID, seed=1):
    mat = tabulate_material(texels=(texels, texels), grid=grid, **kind)
    return partial_capture(mat, default_manifest((texels, texels), 0.04), noise=0.01,
                           scale_range=(0.5, 2.0), seed=seed)


@pytest.fixture(scope="module")
def brushed24():
    return capture(BRUSHED, 24)


# -- the matching machinery ------------------------------------------------------------------
def test_fft_correlations_equal_direct_masked_sums(rng):
    g = NDFGrid(6, 16)
    d = rng.random((3, 6, 16)).astype(np.float32)
    m = rng.random((3, 6, 16)) > 0.4
    f, _ = shape_features(d, m)
    n, sxx, syy, sxy = correlations_all(TargetSpectra(f[:1], m[:1]), ExampleSpectra(f, m), 16)
    for y, s in [(1, 3), (2, 11)]:
        fy = g.rotate(f[y], s * 2 * np.pi / 16)          # NDFGrid.rotate: exact cyclic shift
        my = g.rotate(m[y].astype(float), s * 2 * np.pi / 16)
        direct = [(m[0] * my).sum(), (f[0] ** 2 * my).sum(), (m[0] * fy ** 2).sum(),
                  (f[0] * fy).sum()]
        np.testing.assert_allclose([a[s, 0, y] for a in (n, sxx, syy, sxy)], direct, rtol=1e-4)


def test_sub_bin_rotation_is_recovered_to_a_twelfth_of_a_bin():
    """A partial anisotropic NDF turned by a fractional angle is matched at that angle
    (resolution 2π/(96·12): 1152 angles, finer than the paper's M = 1000)."""
    table = GRID.tabulate(make_ndf("ggx", 0.1, 0.4))
    true = np.radians([17.3, 200.9, 63.05])
    turned = GRID.rotate(np.broadcast_to(table, (3,) + GRID.shape), true).astype(np.float32)
    known = np.zeros((3,) + GRID.shape, bool)
    known[:, :20, 10:50] = True                            # a patch, as a single view sees
    full = np.ones_like(known)
    gx, _ = shape_features(turned * known, known)
    gy, _ = shape_features(np.broadcast_to(table, (3,) + GRID.shape).astype(np.float32), full)
    step = 2 * np.pi / 96
    sh = np.round(true / step).astype(int)
    angle, dist, _ = refine_rotation(gx, known, gy, full, sh, 10.0, 0)
    err = np.abs(np.angle(np.exp(1j * (angle - true))))
    assert np.all(err <= step / 12 / 2 + 1e-6) and np.all(dist < 1e-3)


# -- the fallback ------------------------------------------------------------------------------
def test_fallback_keeps_observed_bins_and_interpolates_in_phi():
    g = NDFGrid(3, 8)
    t = np.zeros((1, 3, 8), np.float32)
    o = np.zeros((1, 3, 8), bool)
    t[0, :2, 1], t[0, :2, 5] = 1.0, 5.0
    o[0, :2, [1, 5]] = True
    out = fallback_fill(g, t, o)
    np.testing.assert_allclose(out[0, 0], [2, 1, 2, 3, 4, 5, 4, 3])
    assert np.all(out[0, 2] >= 0) and np.all(out[0, 2] <= out[0, 1].max())  # tail never rises


# -- must-show 1: synthesis recovers what was not observed ----------------------------------
@pytest.mark.parametrize("kind", [BRUSHED, SATIN], ids=["brushed-concentric", "satin-checker"])
def test_synthesis_fills_unobserved_bins_within_ten_percent(kind, brushed24):
    pc = brushed24 if kind is BRUSHED else capture(SATIN, 24)
    res = synthesize(GRID, pc.tables, pc.observed, progress=False)
    assert isinstance(res, SynthesisResult)
    unobserved = ~pc.observed
    err = relative_l2(res.tables, pc.truth, unobserved)
    fallback = relative_l2(fallback_fill(GRID, pc.tables, pc.observed), pc.truth, unobserved)
    reach = reachable_rings(pc.observed)
    err_reach = relative_l2(res.tables, pc.truth, unobserved & reach[None, :, None])
    print(f"\n{kind['ndf']}: unobserved-bin error {err:.3f} (reachable rings {err_reach:.3f}), "
          f"fallback {fallback:.3f}, coverage {pc.observed.mean():.2f} -> "
          f"{(pc.observed | res.synthesized).mean():.2f}")
    assert err <= 0.10 and fallback >= 0.50
    assert err_reach <= 0.05
    # observed bins are kept, synthesised ones are exactly the filled holes
    np.testing.assert_array_equal(res.tables[pc.observed], pc.tables[pc.observed])
    assert not np.any(res.synthesized & pc.observed)
    assert np.median(res.confidence) > 0.8 and res.confidence.min() >= 0.0


# -- must-show 2: the accelerated search against brute force ---------------------------------
def test_accelerated_matches_brute_force_with_100x_fewer_distances(brushed24):
    pc = brushed24
    acc = synthesize(GRID, pc.tables, pc.observed, method="accelerated", progress=False)
    ref = synthesize(GRID, pc.tables, pc.observed, method="brute", progress=False)
    unobserved = ~pc.observed
    e_acc = relative_l2(acc.tables, pc.truth, unobserved)
    e_ref = relative_l2(ref.tables, pc.truth, unobserved)
    ratio = ref.stats["distance_evaluations"] / acc.stats["distance_evaluations"]
    print(f"\naccelerated {e_acc:.4f} vs brute {e_ref:.4f}; distance evaluations "
          f"{acc.stats['distance_evaluations']} vs {ref.stats['distance_evaluations']} "
          f"({ratio:.0f}x fewer)")
    assert e_acc <= 1.10 * e_ref
    assert ratio >= 100


# -- must-show 3: no good example elsewhere -> low confidence, not silently filled ------------
def test_texels_without_a_good_example_are_low_confidence():
    w = 24
    base = tabulate_material(texels=(w, w), grid=GRID, **BRUSHED)
    odd = [GRID.tabulate(make_ndf("beckmann", 0.45)), GRID.tabulate(make_ndf("satin2", 0.1, 0.3)),
           GRID.tabulate(make_ndf("ggx", 0.3, 0.05))]
    index = np.zeros((w, w), np.int64)
    unique = [(3, 5), (12, 17), (20, 8)]
    for k, (r, c) in enumerate(unique):
        index[r, c] = k + 1
    mat = Material(grid=GRID, ndf=np.concatenate([base.ndf, odd]), ndf_index=index,
                   rotation=base.rotation, ks=0.04, eta=1.5, albedo=(0, 0, 0))
    pc = partial_capture(mat, default_manifest((w, w), 0.04), noise=0.01,
                         scale_range=(0.5, 2.0), seed=2)
    res = synthesize(GRID, pc.tables, pc.observed, progress=False)
    u = [r * w + c for r, c in unique]
    others = np.setdiff1d(np.arange(w * w), u)
    print(f"\nunique-NDF texels: confidence {res.confidence[u]}, synthesised fraction "
          f"{res.synthesized[u].mean(axis=(1, 2))}; others median {np.median(res.confidence[others]):.2f}")
    assert np.all(res.confidence[u] < 0.3)
    assert not np.any(res.complete[u])
    assert np.quantile(res.confidence[others], 0.05) > 0.7


# -- the dictionary of canonical NDFs -------------------------------------------------------------
def test_dictionary_reproduces_tables_in_the_material_convention(rng):
    w = 12
    mat = tabulate_material(texels=(w, w), grid=GRID, **SATIN | {"pattern": "concentric"})
    tables = (mat.texel_ndfs().reshape(-1, *GRID.shape)
              * rng.uniform(0.5, 2.0, w * w)[:, None, None]).astype(np.float32)
    canonical, index, rotation = to_dictionary(GRID, tables, n_atoms=2)
    assert canonical.shape[1:] == GRID.shape and index.shape == rotation.shape == (w * w,)
    assert dictionary_error(GRID, tables, canonical, index, rotation) < 0.03
    # the material folder's convention: D_x(h) = D_index(R_z(−angle) h)
    out = Material(grid=GRID, ndf=canonical, ndf_index=index.reshape(w, w),
                   rotation=rotation.reshape(w, w), ks=0.04, eta=1.5, albedo=(0, 0, 0))
    rel = relative_l2(GRID.normalise(out.texel_ndfs().reshape(-1, *GRID.shape)),
                      GRID.normalise(tables), np.ones(tables.shape, bool))
    assert rel < 0.03


# -- memory-mapped input, resume, bad input ----------------------------------------------------
def test_memmap_input_and_resume_from_workdir(tmp_path):
    pc = capture(BRUSHED, 16, grid=COARSE)
    path = tmp_path / "tables.npy"
    np.save(path, pc.tables)
    tables = np.load(path, mmap_mode="r")
    first = synthesize(COARSE, tables, pc.observed, progress=False, workdir=tmp_path / "w",
                       chunk=64)
    state = (tmp_path / "w" / "synthesis_state.json").read_text()
    assert '"chunks_done": 4' in state
    again = synthesize(COARSE, tables, pc.observed, progress=False, workdir=tmp_path / "w",
                       chunk=64)
    np.testing.assert_array_equal(np.asarray(first.tables), np.asarray(again.tables))
    assert relative_l2(first.tables, pc.truth, ~pc.observed) < 0.15


def test_bad_input_is_refused():
    t = np.zeros((4,) + COARSE.shape, np.float32)
    with pytest.raises(ValueError, match="observed"):
        synthesize(COARSE, t, np.zeros((4, 16, 47), bool), progress=False)
    with pytest.raises(ValueError, match="unknown synthesis method"):
        synthesize(COARSE, t, t > 0, method="fast", progress=False)
