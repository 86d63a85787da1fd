"""The numpy model of microfacet/: grid, analytic NDFs, σ, Fresnel, normalisation."""
import numpy as np
import pytest

from microfacet import analytic, ops
from microfacet.grid import NDFGrid, rotate_z, spherical_to_vector
from microfacet.procedural import tabulate_material
from microfacet.brdf import BRDF

GRID = NDFGrid()


def random_dirs(rng, n, max_theta=np.pi / 2):
    t = np.arccos(rng.uniform(np.cos(max_theta), 1.0, n))
    return spherical_to_vector(t, rng.uniform(0, 2 * np.pi, n))


@pytest.mark.parametrize("kind", analytic.NDF_KINDS)
def test_tabulated_tables_are_normalised(kind):
    table = GRID.tabulate(analytic.make_ndf(kind, 0.15, 0.4))
    assert table.min() >= 0
    assert table.ravel() @ GRID.normalisation_weights == pytest.approx(1.0, abs=1e-12)
    # σ(n) = 1 for a normalised D (docs/method.md §2)
    assert (GRID.projected_area_matrix([[0, 0, 1.0]]) @ table.ravel())[0] == pytest.approx(1.0, abs=1e-9)


@pytest.mark.parametrize("au,av", [(0.1, 0.1), (0.2, 0.5), (0.6, 0.3)])
def test_sigma_of_tabulated_ggx_is_smith(au, av, rng):
    """σ(k) = (k·n)(1 + Λ(k)) for GGX (Heitz 2014), so G1 = (k·n)/σ is Smith's G1."""
    table = GRID.tabulate(analytic.make_ndf("ggx", au, av))
    k = random_dirs(rng, 200, np.radians(85))
    sigma = GRID.projected_area_matrix(k) @ table.ravel()
    exact = k[:, 2] * (1 + analytic.ggx_lambda(k, au, av))
    assert np.max(np.abs(sigma / exact - 1)) < 5e-3


def test_bilinear_evaluation_is_exact_at_centres_and_periodic():
    rng = np.random.default_rng(0)
    table = rng.uniform(size=GRID.shape)
    c = GRID.centre_directions
    assert np.allclose(GRID.evaluate(table, c[4:-1]), table[4:-1], atol=1e-9)
    # across φ = 0 the interpolation wraps to the last column
    h = spherical_to_vector(GRID.theta_centres[10], 1e-9)
    assert GRID.evaluate(table, h) == pytest.approx(0.5 * (table[10, 0] + table[10, -1]), rel=1e-6)


def test_rotation_by_bins_is_cyclic_shift_and_matches_evaluation(rng):
    table = GRID.tabulate(analytic.make_ndf("satin2", 0.1, 0.3))
    step = 2 * np.pi / GRID.n_phi
    assert np.allclose(GRID.rotate(table, 7 * step), np.roll(table, 7, axis=1))
    angle = 0.7321
    h = random_dirs(rng, 500, np.radians(80))
    # D'(h) = D(R_{-angle} h)
    direct = GRID.evaluate(GRID.tabulate(lambda v: analytic.satin2(rotate_z(v, -angle), 0.1, 0.3)), h)
    assert np.allclose(GRID.rotate(table, angle).ravel() @ GRID.interpolation_matrix(h).T.toarray(),
                       direct, rtol=0.05, atol=0.05 * direct.max())


def test_fresnel_normalised():
    c = np.linspace(0, 1, 11)
    f = ops.fresnel_normalised(ops.NP, c, 1.5)
    assert f[-1] == pytest.approx(1.0)
    assert ops.fresnel_dielectric(ops.NP, 1.0, 1.5) == pytest.approx(0.04)
    assert ops.fresnel_dielectric(ops.NP, 0.0, 1.5) == pytest.approx(1.0)
    assert np.all(np.diff(f) < 0)  # rises towards grazing
    # the rise vanishes as η → ∞ and is largest as η → 1
    assert ops.fresnel_normalised(ops.NP, 0.3, 1e4) == pytest.approx(1.0, abs=1e-3)
    assert ops.fresnel_normalised(ops.NP, 0.3, 1.05) > ops.fresnel_normalised(ops.NP, 0.3, 1.5)


def test_brdf_matches_closed_form_ggx(rng):
    au, av, eta = 0.25, 0.5, 1.5
    m = tabulate_material("ggx", au, av, eta=eta, ks=ops.fresnel_dielectric(ops.NP, 1.0, eta))
    wi, wo = random_dirs(rng, 2000, np.radians(80)), random_dirs(rng, 2000, np.radians(80))
    z = np.zeros(len(wi), int)
    f = BRDF(m)(z, z, wi, wo)[:, 0]
    h = (wi + wo) / np.linalg.norm(wi + wo, axis=1, keepdims=True)
    g = 1 / ((1 + analytic.ggx_lambda(wi, au, av)) * (1 + analytic.ggx_lambda(wo, au, av)))
    ref = ops.fresnel_dielectric(ops.NP, np.sum(wi * h, 1), eta) * analytic.ggx(h, au, av) * g / (
        4 * wi[:, 2] * wo[:, 2])
    rel = np.sqrt(np.mean((f - ref) ** 2) / np.mean(ref ** 2))
    assert rel < 0.01


def test_alias_tables_reproduce_the_distribution():
    from microfacet.tables import alias_tables, bin_masses
    tables = np.stack([GRID.tabulate(analytic.make_ndf(k, 0.05, 0.3)) for k in analytic.NDF_KINDS])
    pmf = bin_masses(GRID, tables)
    prob, alias = alias_tables(pmf)
    n = pmf.shape[1]
    rebuilt = prob / n
    for r in range(len(pmf)):
        np.add.at(rebuilt[r], alias[r], (1 - prob[r]) / n)
    assert np.allclose(rebuilt, pmf, atol=1e-12)
    assert np.all((prob >= 0) & (prob <= 1 + 1e-12))


def test_masking_is_smith_g1_for_ggx(rng):
    au, av = 0.3, 0.1
    m = tabulate_material("ggx", au, av, rotation_deg=40.0, texels=(3, 2), pattern="uniform")
    k = random_dirs(rng, 300, np.radians(80))
    rows, cols = rng.integers(0, 2, 300), rng.integers(0, 3, 300)
    g1 = BRDF(m).masking(rows, cols, k)
    exact = 1 / (1 + analytic.ggx_lambda(rotate_z(k, -np.radians(40.0)), au, av))
    assert np.max(np.abs(g1 / exact - 1)) < 5e-3
